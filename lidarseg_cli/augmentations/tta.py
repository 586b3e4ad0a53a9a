"""Test-time augmentation: predict several transformed views of a batch and average their softmax.

Views are the product flips × rotations × scales (× translations when given) of ``EvalConfig``
(SPEC §4: 4 × 3 × 3 = 36 views by default; 108 with three translations). A view is a point-level
transform (flip, then rotate about z, scale, translate), so every model family sees a genuinely
different input (a range-view model a different range image); per-point order is unchanged, so the
views' per-point softmaxes are averaged directly. The caller takes the argmax.
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass, replace
from typing import Any

import torch

from lidarseg_cli.data.batch import PointBatch

AUTO_POINTS_PER_FORWARD = 1 << 20
"""With ``batch_views=None``, views are stacked until one forward holds about this many points."""


@dataclass(frozen=True)
class View:
    """One test-time view: flip ("none", "x", "y", "xy"), then rotate about z (radians), scale, translate."""

    flip: str = "none"
    rotation: float = 0.0
    scale: float = 1.0
    translation: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if self.flip not in ("none", "x", "y", "xy"):
            raise ValueError(f"flip must be none, x, y or xy, got {self.flip!r}")
        if self.scale <= 0:
            raise ValueError(f"scale must be positive, got {self.scale}")

    @property
    def is_identity(self) -> bool:
        return self.flip == "none" and self.rotation == 0 and self.scale == 1 and not any(self.translation)

    def apply(self, points: torch.Tensor) -> torch.Tensor:
        """The transformed copy of ``points [N, F]`` (only x, y, z change)."""
        out = points.clone()
        x, y = points[:, 0].double(), points[:, 1].double()
        if "x" in self.flip:
            x = -x
        if "y" in self.flip:
            y = -y
        c, s = math.cos(self.rotation), math.sin(self.rotation)
        x, y = c * x - s * y, s * x + c * y
        z = points[:, 2].double()
        tx, ty, tz = self.translation
        out[:, 0] = (x * self.scale + tx).to(points.dtype)
        out[:, 1] = (y * self.scale + ty).to(points.dtype)
        out[:, 2] = (z * self.scale + tz).to(points.dtype)
        return out

    def as_dict(self) -> dict[str, Any]:
        return {
            "flip": self.flip,
            "rotation": self.rotation,
            "scale": self.scale,
            "translation": list(self.translation),
        }


def tta_views(cfg: Any) -> list[View]:
    """The views of an ``EvalConfig``: product of ``tta_flips`` × ``tta_rotations`` × ``tta_scales``
    (× ``tta_translations`` when non-empty); empty lists count as the identity."""
    flips = list(cfg.tta_flips) or ["none"]
    rotations = [float(r) for r in cfg.tta_rotations] or [0.0]
    scales = [float(s) for s in cfg.tta_scales] or [1.0]
    translations = [tuple(float(v) for v in t) for t in cfg.tta_translations] or [(0.0, 0.0, 0.0)]
    return [
        View(f, r, s, t)  # type: ignore[arg-type]
        for f, r, s, t in itertools.product(flips, rotations, scales, translations)
    ]


def stack_views(batch: PointBatch, views: list[View]) -> PointBatch:
    """One batch holding every scan of ``batch`` once per view (view-major: view 0's scans first)."""
    n = int(batch.offsets[-1])
    points = torch.cat([v.apply(batch.points) for v in views])
    shifts = torch.arange(len(views), device=batch.offsets.device, dtype=batch.offsets.dtype) * n
    offsets = torch.cat([batch.offsets[:1], *((batch.offsets[1:] + s) for s in shifts)])
    meta = [{**m, "tta_view": i} for i in range(len(views)) for m in (batch.meta or [{}] * batch.batch_size)]
    return replace(batch, points=points, offsets=offsets, labels=None, instance=None, meta=meta)


@torch.no_grad()
def predict_tta(
    model: torch.nn.Module,
    batch: PointBatch,
    cfg: Any,
    *,
    batch_views: int | None = None,
    stats: dict[str, Any] | None = None,
) -> torch.Tensor:
    """Mean per-point softmax ``[N, C]`` (float32) of ``model(view(batch))`` over the views of ``cfg``.

    ``cfg`` is an ``EvalConfig`` (its ``tta_*`` lists; the ``tta`` flag is the caller's business).
    ``batch_views`` views are stacked as extra scans of one forward; None = as many as keep a
    forward under :data:`AUTO_POINTS_PER_FORWARD` points. The model's train/eval mode is left as is
    (call ``model.eval()`` first). If ``stats`` is given it receives ``num_views``, ``views_per_forward``,
    ``forwards`` and ``seconds``.
    """
    views = tta_views(cfg)
    n = int(batch.offsets[-1])
    if batch_views is None:
        batch_views = max(1, AUTO_POINTS_PER_FORWARD // max(n, 1))
    if batch_views < 1:
        raise ValueError(f"batch_views must be >= 1, got {batch_views}")
    chunk = min(batch_views, len(views))
    start = time.perf_counter()
    total: torch.Tensor | None = None
    forwards = 0
    for i in range(0, len(views), chunk):
        group = views[i : i + chunk]
        logits = model(stack_views(batch, group))
        probs = torch.softmax(logits.float(), dim=1).reshape(len(group), n, -1).sum(dim=0)
        total = probs if total is None else total + probs
        forwards += 1
    assert total is not None
    if stats is not None:
        stats.update(
            num_views=len(views), views_per_forward=chunk, forwards=forwards, seconds=time.perf_counter() - start
        )
    return total / len(views)
