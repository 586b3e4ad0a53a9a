"""Helpers of the augmentation tests (imported by test modules; not a conftest)."""

from __future__ import annotations

import numpy as np
from helpers import KITTI_SEQ, SEMANTICKITTI_ROOT

from lidarseg_cli.augmentations.base import Scan
from lidarseg_cli.datasets.semantickitti import INFO

KITTI = SEMANTICKITTI_ROOT
SEQ = KITTI_SEQ
TAG = float(1 << 22)
"""Id column of a tagged scan: ``source * TAG + point index`` (exact in float32)."""


def load_scan(index: int) -> Scan:
    points = np.fromfile(SEQ / "velodyne" / f"{index:06d}.bin", dtype=np.float32).reshape(-1, 4)
    raw = np.fromfile(SEQ / "labels" / f"{index:06d}.label", dtype=np.uint32)
    return Scan(points, INFO.map_labels(raw).astype(np.int64), (raw >> 16).astype(np.int64))


def tagged(scan: Scan, source: int) -> Scan:
    """The scan with a fifth column identifying every point: ``source * TAG + index``."""
    n = scan.points.shape[0]
    ids = (source * TAG + np.arange(n, dtype=np.float64)).astype(np.float32)
    return Scan(np.concatenate([scan.points, ids[:, None]], axis=1), scan.labels, scan.instance)


def origin(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Source (0 / 1) and index of every point of a mix of tagged scans."""
    ids = points[:, 4].astype(np.int64)
    return ids // int(TAG), ids % int(TAG)


def check_travel(out: Scan, sources: list[Scan]) -> tuple[np.ndarray, np.ndarray]:
    """Assert every output point, label and instance id is an input point's, unchanged; return its origin."""
    src, idx = origin(out.points)
    assert out.points.dtype == np.float32 and out.labels.dtype == np.int64 and out.instance.dtype == np.int64
    for s, scan in enumerate(sources):
        sel = src == s
        np.testing.assert_array_equal(out.labels[sel], scan.labels[idx[sel]])
        np.testing.assert_array_equal(out.instance[sel], scan.instance[idx[sel]])
        np.testing.assert_array_equal(out.points[sel, 3], scan.points[idx[sel], 3])
    return src, idx
