"""The independent SemanticKITTI evaluator re-implementation on hand-made files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lidarseg_cli.metrics.semantickitti_official import evaluate_predictions, remap


def _write(path: Path, values: list[int]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.asarray(values, dtype=np.uint32).tofile(path)


def test_raw_ids_instances_and_unknown_ids() -> None:
    raw = np.array([10, 252, (7 << 16) | 10, 0, 1, 52, 99, 60, 12345, 81], dtype=np.uint32)
    assert remap(raw).tolist() == [1, 1, 1, 0, 0, 0, 0, 9, 0, 19]


def test_scores_like_the_devkit(tmp_path: Path) -> None:
    root, preds = tmp_path / "data", tmp_path / "preds"
    # truth: car car road road unlabelled(0) outlier(1); car carries an instance id
    _write(root / "sequences/08/labels/000000.label", [(3 << 16) | 10, 10, 40, 40, 0, 1])
    # predictions: car road road 0 car car  (raw ids; 0 = predicted ignore)
    _write(preds / "sequences/08/predictions/000000.label", [10, 40, 40, 0, 10, 10])
    result = evaluate_predictions(root, preds, ["08"])
    # car: tp 1, fp 0 (preds on ignored truth are dropped), fn 1 -> 1/2
    # road: tp 1, fp 1, fn 1 -> 1/3; the other 17 classes are absent and count 0
    assert result.iou["car"] == pytest.approx(0.5)
    assert result.iou["road"] == pytest.approx(1 / 3)
    assert result.iou["person"] == 0.0
    assert result.miou == pytest.approx((0.5 + 1 / 3) / 19)
    assert result.num_scans == 1


def test_train_ids_instead_of_raw_ids_score_wrong(tmp_path: Path) -> None:
    root, preds = tmp_path / "data", tmp_path / "preds"
    _write(root / "sequences/08/labels/000000.label", [10, 40])
    _write(preds / "sequences/08/predictions/000000.label", [0, 8])  # train ids of car and road
    assert evaluate_predictions(root, preds, ["08"]).miou == 0.0
