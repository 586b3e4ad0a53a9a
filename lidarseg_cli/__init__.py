"""lidarseg: train, evaluate, benchmark and run LiDAR semantic-segmentation models."""

from __future__ import annotations

import os
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from lidarseg_cli.api import Inferencer

__version__ = "0.1.0"
__all__ = ["__version__", "load"]


def load(
    checkpoint: str | os.PathLike[str],
    device: str = "auto",
    *,
    backend: str | None = None,
    overrides: list[str] | None = None,
    amp: bool = False,
    tta: bool = False,
    sensor: str | None = None,
    strict: bool = False,
) -> Inferencer:
    """Restore a checkpoint for inference from Python: ``seg = lidarseg_cli.load("best.pt", device="cpu")``.

    ``seg.predict(points)`` labels an ``(N, 4)`` array, ``seg.predict_file(path)`` any file ``lidarseg infer``
    reads; the options are :func:`lidarseg_cli.api.load`'s. Torch is imported here, not by ``import
    lidarseg_cli``, so the CLI still starts without it.
    """
    from lidarseg_cli import api

    return api.load(
        checkpoint,
        device,
        backend=backend,
        overrides=overrides,
        amp=amp,
        tta=tta,
        sensor=sensor,
        strict=strict,
    )
