"""``pointmlp``: a per-point MLP segmentor, the smallest model that satisfies the lidarseg model API."""

from __future__ import annotations

from typing import Any

import torch
from torch import nn
from torch.nn import functional as F

from lidarseg_cli.data.batch import IGNORE_INDEX, PointBatch
from lidarseg_cli.models.api import ModelFamily


class PointMLP(nn.Module):
    """Shared MLP over each point's (x, y, z, intensity, range); no neighbourhood at all."""

    def __init__(self, num_classes: int, hidden: tuple[int, ...] = (32, 32), **_: Any) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        width = 5
        for h in hidden:
            layers += [nn.Linear(width, h), nn.BatchNorm1d(h), nn.ReLU(inplace=True)]
            width = h
        self.body = nn.Sequential(*layers)
        self.head = nn.Linear(width, num_classes)
        self.num_classes = num_classes

    def forward(self, batch: PointBatch) -> torch.Tensor:
        pts = batch.points[:, :4]
        rng = torch.linalg.vector_norm(pts[:, :3], dim=1, keepdim=True)
        return self.head(self.body(torch.cat([pts, rng], dim=1)))

    def loss(self, logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
        return F.cross_entropy(logits, labels, ignore_index=IGNORE_INDEX)


def pointmlp_tiny(num_classes: int, **options: Any) -> PointMLP:
    """Two hidden layers of 32."""
    return PointMLP(num_classes, hidden=(32, 32), **options)


def pointmlp_small(num_classes: int, **options: Any) -> PointMLP:
    """Three hidden layers of 64."""
    return PointMLP(num_classes, hidden=(64, 64, 64), **options)


family = ModelFamily(
    name="pointmlp",
    representation="point",
    variants={"tiny": pointmlp_tiny, "small": pointmlp_small},
    description="per-point MLP (example plugin)",
    default_variant="tiny",
)
