"""Reading user point clouds and writing per-point labels next to them (numpy-only)."""

from lidarseg_cli.io.pointclouds import PointCloud, labels_path, read_pointcloud, write_labels
from lidarseg_cli.io.sensors import SENSOR_PRESETS, SensorConfig

__all__ = ["SENSOR_PRESETS", "PointCloud", "SensorConfig", "labels_path", "read_pointcloud", "write_labels"]
