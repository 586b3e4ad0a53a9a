"""Sensor geometry for range-view models on custom point clouds (``--sensor``): beams and vertical FoV."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, model_validator


class SensorConfig(BaseModel):
    """A spinning LiDAR's rows and vertical field of view (degrees, up positive) for the range projection."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    beams: int = Field(64, ge=1, le=1024, description="laser rows = range-image height")
    fov_up: float = Field(3.0, ge=-90, le=90, description="upper edge of the vertical FoV, degrees")
    fov_down: float = Field(-25.0, ge=-90, le=90, description="lower edge of the vertical FoV, degrees")

    @model_validator(mode="after")
    def _check_fov(self) -> SensorConfig:
        if self.fov_up <= self.fov_down:
            raise ValueError(f"fov_up ({self.fov_up}) must be above fov_down ({self.fov_down})")
        return self


SENSOR_PRESETS: dict[str, SensorConfig] = {
    "hdl64": SensorConfig(beams=64, fov_up=3.0, fov_down=-25.0),  # SemanticKITTI (Velodyne HDL-64E)
    "hdl32": SensorConfig(beams=32, fov_up=10.0, fov_down=-30.0),  # nuScenes (Velodyne HDL-32E)
    "vlp16": SensorConfig(beams=16, fov_up=15.0, fov_down=-15.0),  # Velodyne VLP-16 / Puck
    "os1-64": SensorConfig(beams=64, fov_up=22.5, fov_down=-22.5),  # Ouster OS1-64 (gen 2)
}
"""Named sensors for ``--sensor NAME``."""
