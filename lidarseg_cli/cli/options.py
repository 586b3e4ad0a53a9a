"""Option types shared by several subcommands, so their help texts read the same everywhere."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

PresetOption = Annotated[
    str, typer.Option("--preset", "-p", help="Preset name (see `lidarseg presets list`) or path to a TOML file.")
]
SetOption = Annotated[
    list[str] | None,
    typer.Option("--set", help="Override a preset value, e.g. --set train.lr=0.002 (repeatable; TOML values)."),
]
JsonOption = Annotated[bool, typer.Option("--json", help="Print one JSON document on stdout; logs go to stderr.")]
BackendOption = Annotated[
    str | None, typer.Option("--backend", "-b", help="Sparse backend (see `lidarseg plugins list -g backends`).")
]
DeviceOption = Annotated[
    str, typer.Option("--device", help="Device: auto (CUDA if available, else CPU), cpu, cuda or cuda:N.")
]
CheckpointOption = Annotated[Path, typer.Option("--checkpoint", "-c", help="Checkpoint file written by `train`.")]
