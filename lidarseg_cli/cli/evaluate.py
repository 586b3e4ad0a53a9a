"""``lidarseg eval``: score a checkpoint on a split with the data set's official conventions."""

from __future__ import annotations

from typing import Annotated

import typer

from lidarseg_cli.cli.options import BackendOption, CheckpointOption, DeviceOption, JsonOption
from lidarseg_cli.errors import NotBuiltError


def evaluate(
    checkpoint: CheckpointOption,
    split: Annotated[str, typer.Option("--split", help="Split to evaluate (default: the preset's eval.split).")] = "val",
    tta: Annotated[bool, typer.Option("--tta", help="Test-time augmentation as configured in the preset.")] = False,
    backend: BackendOption = None,
    device: DeviceOption = "auto",
    as_json: JsonOption = False,
) -> None:
    """Evaluate a checkpoint: confusion matrix over all points, mIoU, mAcc, aAcc and per-class IoU."""
    raise NotBuiltError("`lidarseg eval` is not built yet: evaluation lands with the MinkUNet end-to-end release")
