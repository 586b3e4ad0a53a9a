"""Sensor geometry for range-view models on custom point clouds (``--sensor``): beams and vertical FoV."""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from lidarseg_cli.errors import ConfigError

Beams = Annotated[int, Field(ge=1, le=1024, description="laser rows = range-image height")]
Degrees = Annotated[float, Field(ge=-90, le=90, description="elevation in degrees, up positive")]


class SensorConfig(BaseModel):
    """A spinning LiDAR's rows and vertical field of view (degrees, up positive) for the range projection."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    beams: Beams = 64
    fov_up: Degrees = 3.0
    fov_down: Degrees = -25.0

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

SENSOR_HINT = f"use a sensor name ({', '.join(SENSOR_PRESETS)}) or e.g. beams=32,fov_up=10,fov_down=-30"


class SensorSpec(BaseModel):
    """What ``--sensor`` asked for: a preset, or some of beams / fov_up / fov_down (the rest stay the model's)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    text: str = Field(description="the option as given")
    name: str | None = Field(None, description="the preset name, if one was given")
    beams: Beams | None = None
    fov_up: Degrees | None = None
    fov_down: Degrees | None = None

    def resolve(self, base: SensorConfig) -> SensorConfig:
        """``base`` (the model's trained geometry) with the given fields replaced; ConfigError when invalid."""
        given = {k: getattr(self, k) for k in ("beams", "fov_up", "fov_down") if getattr(self, k) is not None}
        try:
            return SensorConfig.model_validate({**base.model_dump(), **given})
        except ValidationError as exc:
            raise ConfigError(f"--sensor {self.text!r}: {_first_error(exc)}", hint=SENSOR_HINT) from None


def _first_error(exc: ValidationError) -> str:
    err = exc.errors()[0]
    loc = ".".join(str(p) for p in err.get("loc", ()) if p != "text")
    msg = str(err.get("msg", "invalid value")).removeprefix("Value error, ")
    return f"{loc}: {msg}" if loc else msg


def parse_sensor(text: str) -> SensorSpec:
    """``--sensor``: a name from :data:`SENSOR_PRESETS` or ``key=value`` pairs (beams, fov_up, fov_down).

    Field types and ranges are checked here (ConfigError, exit 3); ``fov_up > fov_down`` once the
    fields are merged with the model's geometry (:meth:`SensorSpec.resolve`).
    """
    stripped = text.strip()
    preset = SENSOR_PRESETS.get(stripped.lower())
    if preset is not None:
        return SensorSpec(text=text, name=stripped.lower(), **preset.model_dump())
    if "=" not in stripped:
        raise ConfigError(f"--sensor {text!r} is not a known sensor", hint=SENSOR_HINT)
    fields: dict[str, Any] = {}
    for part in stripped.split(","):
        key, sep, value = part.partition("=")
        key, value = key.strip().lower().replace("-", "_"), value.strip()
        if not sep or not key or not value:
            raise ConfigError(f"--sensor {text!r}: {part.strip()!r} is not key=value", hint=SENSOR_HINT)
        if key not in SensorConfig.model_fields:
            known = ", ".join(SensorConfig.model_fields)
            raise ConfigError(f"--sensor {text!r}: unknown key {key!r} (known: {known})", hint=SENSOR_HINT)
        if key in fields:
            raise ConfigError(f"--sensor {text!r}: {key} is given twice", hint=SENSOR_HINT)
        fields[key] = value
    try:
        spec = SensorSpec.model_validate({"text": text, **fields})
    except ValidationError as exc:
        raise ConfigError(f"--sensor {text!r}: {_first_error(exc)}", hint=SENSOR_HINT) from None
    if spec.fov_up is not None and spec.fov_down is not None:
        spec.resolve(SensorConfig())  # both edges given: their order can be checked now
    return spec
