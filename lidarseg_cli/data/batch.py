"""One container for a batch of point clouds, with offsets (Pointcept style).

Scans are concatenated along the point axis; ``offsets[b]:offsets[b + 1]`` are the points of scan
``b``. Every model takes a :class:`PointBatch` and returns per-point logits ``[N, num_classes]`` in
the same order, so evaluation always runs on all original points.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import torch

from lidarseg_cli.datasets.base import IGNORE_INDEX as IGNORE_INDEX  # re-exported for the models and losses


@dataclass
class PointBatch:
    """Points ``[N, F]`` (x, y, z, intensity, ...), train-id labels ``[N]`` and scan offsets ``[B + 1]``."""

    points: torch.Tensor
    offsets: torch.Tensor
    labels: torch.Tensor | None = None
    instance: torch.Tensor | None = None
    meta: list[dict[str, Any]] = field(default_factory=list)

    @property
    def batch_size(self) -> int:
        return int(self.offsets.numel()) - 1

    @property
    def batch_index(self) -> torch.Tensor:
        """Scan index of every point, ``[N]`` int64."""
        counts = self.offsets[1:] - self.offsets[:-1]
        return torch.repeat_interleave(torch.arange(self.batch_size, device=self.points.device), counts)

    def to(self, device: torch.device | str) -> PointBatch:
        def move(t: torch.Tensor | None) -> torch.Tensor | None:
            return None if t is None else t.to(device, non_blocking=True)

        return replace(
            self,
            points=self.points.to(device, non_blocking=True),
            offsets=self.offsets.to(device),
            labels=move(self.labels),
            instance=move(self.instance),
        )

    def scan(self, b: int) -> slice:
        """The slice of scan ``b`` in the concatenated point axis."""
        return slice(int(self.offsets[b]), int(self.offsets[b + 1]))


def collate(samples: Sequence[dict[str, Any]]) -> PointBatch:
    """Concatenate samples ``{"points": [n, F] float32, "labels": [n] int, ...}`` into a batch."""
    points = [np.asarray(s["points"], dtype=np.float32) for s in samples]
    counts = [p.shape[0] for p in points]
    offsets = torch.tensor(np.concatenate([[0], np.cumsum(counts)]), dtype=torch.int64)
    labels = None
    if all(s.get("labels") is not None for s in samples):
        labels = torch.from_numpy(np.concatenate([np.asarray(s["labels"], dtype=np.int64) for s in samples]))
    instance = None
    if all(s.get("instance") is not None for s in samples):
        instance = torch.from_numpy(np.concatenate([np.asarray(s["instance"], dtype=np.int64) for s in samples]))
    meta = [{k: v for k, v in s.items() if k not in ("points", "labels", "instance")} for s in samples]
    return PointBatch(torch.from_numpy(np.concatenate(points)), offsets, labels, instance, meta)
