"""``lidarseg infer``: predict labels for scans and write them in the official formats."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from lidarseg_cli.cli.options import BackendOption, CheckpointOption, DeviceOption, JsonOption
from lidarseg_cli.errors import NotBuiltError


def infer(
    checkpoint: CheckpointOption,
    inputs: Annotated[list[Path], typer.Argument(help="Scan files (.bin) or SemanticKITTI sequence folders.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Output folder for the predictions.")] = Path("predictions"),
    fmt: Annotated[str, typer.Option("--format", help="label (official uint32 raw ids) or npy (train ids).")] = "label",
    submission: Annotated[str | None, typer.Option("--submission", help="zip: also pack an official submission.")] = None,
    render: Annotated[Path | None, typer.Option("--render", help="Write a bird's-eye-view PNG per scan here.")] = None,
    tta: Annotated[bool, typer.Option("--tta", help="Test-time augmentation as configured in the preset.")] = False,
    backend: BackendOption = None,
    device: DeviceOption = "auto",
    as_json: JsonOption = False,
) -> None:
    """Run a trained model on new scans; every input point gets a label."""
    raise NotBuiltError("`lidarseg infer` is not built yet: inference lands with the MinkUNet end-to-end release")
