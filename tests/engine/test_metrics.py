"""Confusion matrix and metric conventions on hand-computed cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from lidarseg_cli.errors import ConfigError
from lidarseg_cli.metrics import ConfusionMatrix, compute_metrics

IGN = 255


def _confusion(pred: list[int], target: list[int], c: int = 3) -> ConfusionMatrix:
    cm = ConfusionMatrix(c, IGN)
    cm.update(torch.tensor(pred), torch.tensor(target))
    return cm


def test_hand_computed_matrix_with_absent_class_and_ignore() -> None:
    # truth:      0 0 0 1 1 IGN IGN ; class 2 never in truth nor prediction
    # prediction: 0 0 1 1 0  2   1
    cm = _confusion([0, 0, 1, 1, 0, 2, 1], [0, 0, 0, 1, 1, IGN, IGN])
    assert cm.square.tolist() == [[2, 1, 0], [1, 1, 0], [0, 0, 0]]
    assert cm.total == 5
    kitti = compute_metrics(cm, "semantickitti", ["x", "y", "z"])
    # class 0: tp 2, fp 1, fn 1 -> 2/4; class 1: tp 1, fp 1, fn 1 -> 1/3; class 2: absent
    assert kitti.iou[0] == pytest.approx(0.5)
    assert kitti.iou[1] == pytest.approx(1 / 3)
    assert math.isnan(kitti.iou[2])
    assert kitti.miou == pytest.approx((0.5 + 1 / 3 + 0) / 3)
    assert kitti.miou_present == pytest.approx((0.5 + 1 / 3) / 2)
    assert kitti.macc == pytest.approx((2 / 3 + 1 / 2) / 2)
    assert kitti.aacc == pytest.approx(3 / 5)
    assert kitti.present_classes == ("x", "y")
    assert kitti.per_class()["z"] is None
    nus = compute_metrics(cm, "nuscenes", ["x", "y", "z"])
    assert nus.miou == pytest.approx(kitti.miou_present)


def test_class_only_predicted_counts_in_union() -> None:
    # class 2 never in truth but predicted once: IoU 0, part of both means; not in mAcc
    cm = _confusion([0, 2, 1], [0, 0, 1])
    m = compute_metrics(cm, "nuscenes")
    assert m.iou == pytest.approx((0.5, 1.0, 0.0))
    assert m.miou == pytest.approx(0.5)
    assert m.macc == pytest.approx((0.5 + 1.0) / 2)
    assert m.present_classes == ("0", "1")


def test_extra_ignore_logit_does_not_leak() -> None:
    # prediction 3 (an extra "ignore" output) and -1 are false negatives of the true class only
    cm = _confusion([3, 3, -1, 1], [0, 0, 1, 1])
    assert cm.square.tolist() == [[0, 0, 0], [0, 1, 0], [0, 0, 0]]
    assert cm.matrix[:, -1].tolist() == [2, 1, 0]
    m = compute_metrics(cm, "semantickitti")
    assert m.iou[0] == 0.0  # union 2 (fn), not NaN
    assert m.iou[1] == pytest.approx(0.5)  # tp 1, fn 1, fp 0
    assert m.aacc == pytest.approx(1 / 4)


def test_accumulates_over_batches_like_one_batch() -> None:
    rng = np.random.default_rng(0)
    pred = rng.integers(0, 5, 1000)
    target = rng.integers(0, 5, 1000)
    target[rng.random(1000) < 0.1] = IGN
    whole = _confusion(pred.tolist(), target.tolist(), 5)
    parts = ConfusionMatrix(5, IGN)
    for chunk in np.array_split(np.arange(1000), 7):
        parts.update(torch.from_numpy(pred[chunk]), torch.from_numpy(target[chunk]))
    assert np.array_equal(whole.matrix, parts.matrix)
    ref = np.zeros((5, 5), dtype=np.int64)
    keep = target != IGN
    np.add.at(ref, (target[keep], pred[keep]), 1)
    assert np.array_equal(whole.square, ref)
    assert whole.matrix.dtype == np.int64


def test_empty_and_unknown_convention() -> None:
    m = compute_metrics(ConfusionMatrix(2), "semantickitti")
    assert m.miou == 0.0 and math.isnan(m.miou_present) and math.isnan(m.aacc)
    with pytest.raises(ConfigError):
        compute_metrics(ConfusionMatrix(2), "coco")
