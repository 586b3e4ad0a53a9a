"""Point-level confusion matrix accumulated over a whole split, and the metrics derived from it.

Rows are ground truth, columns predictions. The matrix has one extra column, *other*, for
predictions outside ``0..C-1`` (e.g. a model's extra "ignore" logit): such a point is a false
negative of its true class and a false positive of no class, so it never leaks into another class.
Points whose ground truth is the ignore index (or outside ``0..C-1``) are not counted at all.

mIoU conventions (SPEC §6):

``semantickitti``
    The official evaluator: the mean over *all* classes; a class absent from both truth and
    prediction has IoU 0 (its union is 0 and the devkit divides by ``union + 1e-15``).
``nuscenes``
    The nuscenes-devkit: the nan-mean over classes whose union is non-empty.
``present``
    The same nan-mean over classes with a non-empty union, for data sets that are no official
    benchmark and hold only some of the classes (the synthetic scenes have 14 of the 19).

Whatever the convention, ``miou_present`` is the nan-mean over classes with a non-empty union.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from lidarseg_cli.errors import ConfigError

if TYPE_CHECKING:
    import torch

CONVENTIONS = ("semantickitti", "nuscenes", "present")
"""Known mIoU conventions."""


class ConfusionMatrix:
    """An ``int64`` confusion matrix ``[C, C + 1]`` (truth × prediction, last column = other)."""

    def __init__(self, num_classes: int, ignore_index: int = 255) -> None:
        if num_classes < 1:
            raise ValueError("num_classes must be positive")
        self.num_classes = num_classes
        self.ignore_index = ignore_index
        self.matrix = np.zeros((num_classes, num_classes + 1), dtype=np.int64)

    def update(self, pred: torch.Tensor, target: torch.Tensor) -> None:
        """Add one batch of predicted and true train ids (any shape, same number of elements)."""
        import torch

        pred = pred.reshape(-1).long()
        target = target.reshape(-1).long().to(pred.device)
        if pred.numel() != target.numel():
            raise ValueError(f"{pred.numel()} predictions for {target.numel()} labels")
        c = self.num_classes
        valid = (target != self.ignore_index) & (target >= 0) & (target < c)
        pred, target = pred[valid], target[valid]
        pred = torch.where((pred >= 0) & (pred < c), pred, torch.full_like(pred, c))
        counts = torch.bincount(target * (c + 1) + pred, minlength=c * (c + 1))
        self.matrix += counts.cpu().numpy().astype(np.int64).reshape(c, c + 1)

    def merge(self, other: ConfusionMatrix) -> None:
        """Add another matrix of the same shape (e.g. from another worker)."""
        if other.matrix.shape != self.matrix.shape:
            raise ValueError("confusion matrices of different shapes")
        self.matrix += other.matrix

    @property
    def square(self) -> np.ndarray:
        """The ``[C, C]`` truth × prediction part (without the *other* column)."""
        return self.matrix[:, : self.num_classes]

    @property
    def total(self) -> int:
        """Number of counted points (ground truth not ignored)."""
        return int(self.matrix.sum())


@dataclass(frozen=True)
class SegMetrics:
    """Metrics of one confusion matrix; NaN where a value is undefined (e.g. a class never seen)."""

    convention: str
    class_names: tuple[str, ...]
    iou: tuple[float, ...]
    miou: float
    miou_present: float
    macc: float
    aacc: float
    present_classes: tuple[str, ...]
    num_points: int

    def per_class(self) -> dict[str, float | None]:
        """Class name → IoU (``None`` for NaN), JSON-ready."""
        return {n: (None if math.isnan(v) else v) for n, v in zip(self.class_names, self.iou, strict=True)}

    def as_dict(self) -> dict[str, Any]:
        """The scalar metrics and per-class IoU as plain JSON-compatible data."""
        return {
            "miou": self.miou,
            "miou_present": self.miou_present,
            "macc": self.macc,
            "aacc": self.aacc,
            "per_class": self.per_class(),
            "present_classes": list(self.present_classes),
            "num_points": self.num_points,
            "convention": self.convention,
        }


def _nanmean(values: np.ndarray) -> float:
    values = values[~np.isnan(values)]
    return float(values.mean()) if values.size else math.nan


def compute_metrics(
    confusion: ConfusionMatrix, convention: str, class_names: list[str] | tuple[str, ...] | None = None
) -> SegMetrics:
    """IoU per class, mIoU by ``convention``, ``miou_present``, mAcc (mean recall) and aAcc."""
    if convention not in CONVENTIONS:
        raise ConfigError(f"unknown mIoU convention {convention!r}", hint=f"use one of: {', '.join(CONVENTIONS)}")
    c = confusion.num_classes
    names = tuple(class_names) if class_names is not None else tuple(str(i) for i in range(c))
    if len(names) != c:
        raise ValueError(f"{len(names)} class names for {c} classes")
    m = confusion.matrix.astype(np.float64)
    tp = np.diag(m[:, :c])
    truth = m.sum(axis=1)  # tp + fn (fn includes predictions outside 0..C-1)
    predicted = m[:, :c].sum(axis=0)  # tp + fp
    union = truth + predicted - tp
    with np.errstate(divide="ignore", invalid="ignore"):
        iou = np.where(union > 0, tp / union, np.nan)
        recall = np.where(truth > 0, tp / truth, np.nan)
    miou_present = _nanmean(iou)
    miou = float(np.nan_to_num(iou, nan=0.0).mean()) if convention == "semantickitti" else miou_present
    total = m.sum()
    return SegMetrics(
        convention=convention,
        class_names=names,
        iou=tuple(float(v) for v in iou),
        miou=miou,
        miou_present=miou_present,
        macc=_nanmean(recall),
        aacc=float(tp.sum() / total) if total > 0 else math.nan,
        present_classes=tuple(n for n, t in zip(names, truth, strict=True) if t > 0),
        num_points=int(total),
    )
