"""An independent re-implementation of the official SemanticKITTI evaluator's conventions.

Mirrors ``evaluate_semantics.py`` / ``np_ioueval.py`` of the semantic-kitti-api, written separately
from the toolbox's own evaluation path so the two can cross-check each other:

* predictions are read from ``PREDS/sequences/SS/predictions/NNNNNN.label`` as ``uint32`` **raw**
  ids, ground truth from ``ROOT/sequences/SS/labels/NNNNNN.label``; both are masked with ``0xFFFF``
  and mapped through the devkit's ``learning_map`` (raw → 0..19, 0 = ignore, unknown raw ids → 0);
* a 20 × 20 confusion matrix ``[prediction, truth]``; points whose truth is 0 are dropped (the
  devkit zeroes the ignored *truth* columns); a prediction of 0 is a false negative only;
* IoU = tp / (tp + fp + fn + 1e-15) and the mIoU averages classes 1..19, absent classes counting 0.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lidarseg_cli.errors import DataError

LEARNING_MAP: dict[int, int] = {
    0: 0, 1: 0, 10: 1, 11: 2, 13: 5, 15: 3, 16: 5, 18: 4, 20: 5, 30: 6, 31: 7, 32: 8, 40: 9, 44: 10,
    48: 11, 49: 12, 50: 13, 51: 14, 52: 0, 60: 9, 70: 15, 71: 16, 72: 17, 80: 18, 81: 19, 99: 0,
    252: 1, 253: 7, 254: 6, 255: 8, 256: 5, 257: 5, 258: 4, 259: 5,
}  # fmt: skip
"""The devkit's ``learning_map`` (semantic-kitti.yaml): raw semantic id → 0..19."""

CLASS_NAMES: tuple[str, ...] = (
    "unlabeled", "car", "bicycle", "motorcycle", "truck", "other-vehicle", "person", "bicyclist",
    "motorcyclist", "road", "parking", "sidewalk", "other-ground", "building", "fence", "vegetation",
    "trunk", "terrain", "pole", "traffic-sign",
)  # fmt: skip
"""The devkit's class names, index = devkit id (0 = ignored)."""

NUM_CLASSES = 20
_LUT = np.zeros(max(LEARNING_MAP) + 100, dtype=np.int64)
for _raw, _cls in LEARNING_MAP.items():
    _LUT[_raw] = _cls


def remap(raw: np.ndarray) -> np.ndarray:
    """Raw uint32 labels → devkit ids 0..19 (instance bits dropped, unknown ids → 0)."""
    semantic = (raw.astype(np.uint32) & 0xFFFF).astype(np.int64)
    out = np.zeros_like(semantic)
    inside = semantic < _LUT.size
    out[inside] = _LUT[semantic[inside]]
    return out


@dataclass(frozen=True)
class OfficialResult:
    """The evaluator's numbers: per-class IoU over devkit ids 1..19, their mean, accuracy."""

    iou: dict[str, float]
    miou: float
    accuracy: float
    confusion: np.ndarray
    num_scans: int


def _read_label(path: Path) -> np.ndarray:
    if not path.is_file():
        raise DataError(f"label file {path} is missing")
    size = path.stat().st_size
    if size % 4:
        raise DataError(f"{path} is not a uint32 label file ({size} bytes)")
    return np.fromfile(path, dtype=np.uint32)


def evaluate_predictions(dataset_root: Path, predictions_root: Path, sequences: list[str]) -> OfficialResult:
    """Score ``predictions_root/sequences/SS/predictions`` against ``dataset_root``'s labels."""
    conf = np.zeros((NUM_CLASSES, NUM_CLASSES), dtype=np.int64)  # [pred, truth] as in the devkit
    scans = 0
    for seq in sequences:
        label_dir = Path(dataset_root) / "sequences" / seq / "labels"
        files = sorted(label_dir.glob("*.label"))
        if not files:
            raise DataError(f"no ground-truth labels in {label_dir}")
        for label_file in files:
            truth = remap(_read_label(label_file))
            pred_file = Path(predictions_root) / "sequences" / seq / "predictions" / label_file.name
            pred = remap(_read_label(pred_file))
            if pred.shape != truth.shape:
                raise DataError(f"{pred_file} has {pred.size} labels, the scan has {truth.size} points")
            np.add.at(conf, (pred, truth), 1)
            scans += 1
    conf[:, 0] = 0  # ignored truth
    tp = np.diag(conf).astype(np.float64)
    fp = conf.sum(axis=1) - tp
    fn = conf.sum(axis=0) - tp
    union = tp + fp + fn + 1e-15
    iou = tp / union
    include = np.arange(1, NUM_CLASSES)
    total = tp[include].sum() + fp[include].sum() + 1e-15
    return OfficialResult(
        iou={CLASS_NAMES[i]: float(iou[i]) for i in include},
        miou=float(iou[include].mean()),
        accuracy=float(tp.sum() / total),
        confusion=conf,
        num_scans=scans,
    )
