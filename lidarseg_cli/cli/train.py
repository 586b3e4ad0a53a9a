"""``lidarseg train``: train a model from a preset."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from lidarseg_cli.cli.options import BackendOption, DeviceOption, JsonOption, PresetOption, SetOption
from lidarseg_cli.config.presets import resolve
from lidarseg_cli.errors import NotBuiltError


def train(
    preset: PresetOption,
    overrides: SetOption = None,
    amp: Annotated[
        bool | None, typer.Option("--amp/--no-amp", help="Mixed precision (bfloat16 on CPU, float16 on CUDA).")
    ] = None,
    backend: BackendOption = None,
    device: DeviceOption = "auto",
    work_dir: Annotated[
        Path | None, typer.Option("--work-dir", "-w", help="Where checkpoints and logs go (default: work_dirs/PRESET).")
    ] = None,
    seed: Annotated[int | None, typer.Option("--seed", help="Random seed (default: the preset's train.seed).")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Continue the run in --work-dir from its last checkpoint.")] = False,
    as_json: JsonOption = False,
) -> None:
    """Train the model of a preset on its data set, validating periodically and keeping last/best checkpoints."""
    resolve(preset, overrides or [])
    raise NotBuiltError("`lidarseg train` is not built yet: training lands with the MinkUNet end-to-end release")
