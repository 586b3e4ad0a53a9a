"""``lidarseg profile``: parameters, compute and where the time goes for one preset."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from lidarseg_cli.cli.options import BackendOption, DeviceOption, JsonOption, PresetOption, SetOption
from lidarseg_cli.config.presets import resolve
from lidarseg_cli.errors import NotBuiltError


def profile(
    preset: PresetOption,
    overrides: SetOption = None,
    scan: Annotated[Path | None, typer.Option("--scan", help="Scan to profile on (.bin); default: a synthetic scan.")] = None,
    backend: BackendOption = None,
    device: DeviceOption = "auto",
    as_json: JsonOption = False,
) -> None:
    """Report trainable parameters, multiply-accumulates, per-layer time and peak memory of a preset's model."""
    resolve(preset, overrides or [])
    raise NotBuiltError("`lidarseg profile` is not built yet: it lands with the MinkUNet end-to-end release")
