"""InstanceCopy (FRNet): paste the other scan's points of rare / instance classes into this scan.

Classes (train ids): SemanticKITTI 1–7, 11, 15, 17, 18 (bicycle … motorcyclist, other-ground, trunk,
pole, traffic-sign); nuScenes 0–9. The pasted points keep their coordinates, labels and instance ids.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from lidarseg_cli.augmentations.base import Scan, check_columns, class_mask, concat, sensor_defaults, take

Result = tuple[np.ndarray, np.ndarray | None, np.ndarray | None]


@dataclass(frozen=True)
class InstanceCopy:
    """Append the other scan's points whose label is in ``classes`` (default: ``dataset``'s list)."""

    classes: tuple[int, ...] | None = None
    dataset: str = "semantickitti"
    api_version: int = 1
    mixes: bool = True

    def __post_init__(self) -> None:
        classes = sensor_defaults(self.dataset).instance_copy_classes if self.classes is None else self.classes
        object.__setattr__(self, "classes", tuple(int(c) for c in classes))

    def copy(self, scan: Scan, other: Scan) -> Scan:
        check_columns(scan, other)
        assert self.classes is not None
        return concat([scan, take(other, class_mask(other.labels, self.classes, other.points.shape[0]))])

    def __call__(
        self,
        points: np.ndarray,
        labels: np.ndarray | None,
        instance: np.ndarray | None,
        rng: np.random.Generator,
        *,
        other: Sequence[np.ndarray | None],
    ) -> Result:
        return tuple(self.copy(Scan(points, labels, instance), Scan(*other)))  # type: ignore[return-value]
