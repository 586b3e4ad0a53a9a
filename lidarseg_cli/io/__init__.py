"""Reading user point clouds and writing per-point labels next to them (numpy-only); ``--sensor`` geometry."""

from lidarseg_cli.io.pointclouds import PointCloud, labels_path, read_pointcloud, write_labels
from lidarseg_cli.io.sensors import SENSOR_PRESETS, SensorConfig, SensorSpec, parse_sensor

__all__ = [
    "SENSOR_PRESETS",
    "PointCloud",
    "SensorConfig",
    "SensorSpec",
    "labels_path",
    "parse_sensor",
    "read_pointcloud",
    "write_labels",
]
