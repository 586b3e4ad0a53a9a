"""Official nuScenes-lidarseg submissions: the devkit validates them and its mIoU equals ours."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from nusc_helpers import make_dataroot

from lidarseg_cli.config.schema import DatasetConfig
from lidarseg_cli.datasets import nuscenes
from lidarseg_cli.datasets.nuscenes_splits import SCENE_SPLITS
from lidarseg_cli.datasets.submissions import (
    NuScenesSubmissionWriter,
    SubmissionMeta,
    read_nuscenes_submission,
    to_submission_ids,
    write_nuscenes_submission,
)
from lidarseg_cli.errors import DataError, UsageError
from lidarseg_cli.metrics import ConfusionMatrix, compute_metrics

MINI = [*SCENE_SPLITS["mini_train"], *SCENE_SPLITS["mini_val"]]
# a few classes only (car, driveable_surface, manmade, vegetation, terrain + ignored noise/ego): the others
# are absent from truth, so the nan-mean convention matters
FEW = [17, 24, 28, 30, 27, 0, 31]


@pytest.fixture
def mini(tmp_path: Path, nusc_sample: Path):
    return make_dataroot(tmp_path / "nuscenes", "v1.0-mini", MINI, samples=3, seed=5, fine_ids=FEW)


def _truth(root: Path, split: str) -> dict[str, np.ndarray]:
    cfg = DatasetConfig(name="nuscenes", root=str(root), version="v1.0-mini")
    out = {}
    for ref in nuscenes.list_scans(cfg, split):
        scan = nuscenes.read_nuscenes_scan(ref)
        assert scan.raw is not None
        out[nuscenes.sample_data_token(ref.scan_id)] = nuscenes.INFO.map_labels(scan.raw).astype(np.int64)
    return out


def _predict(truth: dict[str, np.ndarray], seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    preds = {}
    for token, lab in truth.items():
        noisy = rng.choice(np.array([0, 1, 3, 6, 10, 14]), lab.size)  # barrier, bicycle, pedestrian: never in truth
        keep = (rng.random(lab.size) < 0.6) & (lab != 255)
        preds[token] = np.where(keep, lab, noisy).astype(np.int64)
    return preds


@pytest.mark.parametrize("eval_set", ["mini_val", "mini_train"])
def test_devkit_validates_and_scores_like_us(mini, tmp_path: Path, referee, eval_set: str) -> None:
    truth = _truth(mini.root, eval_set)
    preds = _predict(truth, seed=len(eval_set))
    out = write_nuscenes_submission(
        tmp_path / "results", eval_set, preds, SubmissionMeta(), expected={t: v.size for t, v in truth.items()}
    )
    meta = json.loads((out / eval_set / "submission.json").read_text())["meta"]
    assert meta == {"use_camera": False, "use_lidar": True, "use_radar": False, "use_map": False, "use_external": False}
    written = np.fromfile(out / "lidarseg" / eval_set / f"{next(iter(preds))}_lidarseg.bin", dtype=np.uint8)
    assert written.min() >= 1 and written.max() <= 16
    back = read_nuscenes_submission(out, eval_set, preds)
    assert all(np.array_equal(back[t], preds[t]) for t in preds)

    answer = referee(
        {
            "op": "evaluate",
            "dataroot": str(mini.root),
            "version": "v1.0-mini",
            "results": str(out),
            "eval_set": eval_set,
        }
    )
    assert answer["valid"], answer.get("error")
    cm = ConfusionMatrix(16, 255)
    for token, lab in truth.items():
        cm.update(torch.from_numpy(preds[token]), torch.from_numpy(lab))
    ours = compute_metrics(cm, nuscenes.INFO.miou_convention, nuscenes.CLASS_NAMES)
    assert ours.miou == pytest.approx(answer["miou"], abs=1e-6)
    for name, iou in zip(nuscenes.CLASS_NAMES, ours.iou, strict=True):
        dk = answer["iou_per_class"][name]
        assert (dk is None and math.isnan(iou)) or iou == pytest.approx(dk, abs=1e-6), name
    absent = [n for n in nuscenes.CLASS_NAMES if answer["iou_per_class"][n] is None]
    zero_truth = [n for n, v in answer["iou_per_class"].items() if v == 0.0]
    assert zero_truth, "some predicted classes are absent from truth (IoU 0, counted by both)"
    sk = compute_metrics(cm, "semantickitti", nuscenes.CLASS_NAMES).miou
    assert len(absent) >= 6  # absent from truth and predictions: skipped by nuScenes, counted 0 by SemanticKITTI
    assert sk == pytest.approx(answer["miou"] * (16 - len(absent)) / 16, abs=1e-6)


def test_devkit_rejects_what_the_writer_prevents(mini, tmp_path: Path, referee) -> None:
    truth = _truth(mini.root, "mini_val")
    preds = {t: np.zeros(v.size, dtype=np.int64) for t, v in truth.items()}
    out = write_nuscenes_submission(tmp_path / "ok", "mini_val", preds)
    token = next(iter(preds))
    np.zeros(truth[token].size, dtype=np.uint8).tofile(out / "lidarseg" / "mini_val" / f"{token}_lidarseg.bin")
    bad = referee(
        {
            "op": "evaluate",
            "dataroot": str(mini.root),
            "version": "v1.0-mini",
            "results": str(out),
            "eval_set": "mini_val",
        }
    )
    assert not bad["valid"] and "between 1 and 16" in bad["error"]
    with pytest.raises(DataError, match=r"outside 1\.\.16"):
        read_nuscenes_submission(out, "mini_val", [token])


def test_writer_checks() -> None:
    assert to_submission_ids(np.array([0, 15, 3])).tolist() == [1, 16, 4]
    assert to_submission_ids(np.array([0, 15])).dtype == np.uint8
    with pytest.raises(UsageError, match=r"outside 0\.\.15"):
        to_submission_ids(np.array([0, 255]))
    with pytest.raises(UsageError, match=r"outside 0\.\.15"):
        to_submission_ids(np.array([-1]))
    with pytest.raises(UsageError, match="integer"):
        to_submission_ids(np.array([0.5]))
    with pytest.raises(UsageError, match="unknown nuScenes eval set"):
        write_nuscenes_submission("/nonexistent", "dev", {})
    with pytest.raises(UsageError, match="missing use_map"):
        write_nuscenes_submission(
            "/nonexistent",
            "val",
            {},
            {"use_camera": False, "use_lidar": True, "use_radar": False, "use_external": False},
        )
    with pytest.raises(UsageError, match="booleans"):
        write_nuscenes_submission("/nonexistent", "val", {}, dict.fromkeys(SubmissionMeta().__dict__, 1))
    with pytest.raises(DataError, match="1 of 2 scans of val have no prediction"):
        write_nuscenes_submission("/nonexistent", "val", {"a": np.zeros(3, int)}, expected={"a": 3, "b": 4})
    with pytest.raises(DataError, match="has 3 labels but the scan has 4 points"):
        write_nuscenes_submission("/nonexistent", "val", {"a": np.zeros(3, int)}, expected={"a": 4})


def test_streaming_writer_writes_submission_json_only_when_complete(tmp_path: Path) -> None:
    out = tmp_path / "sub"
    writer = NuScenesSubmissionWriter(out, "mini_val", SubmissionMeta(use_external=True), expected={"a": 3, "b": 2})
    assert writer.add("a", np.array([0, 15, 3])) == out / "lidarseg" / "mini_val" / "a_lidarseg.bin"
    with pytest.raises(DataError, match="scan c is not in the mini_val eval set"):
        writer.add("c", np.zeros(2, dtype=np.int64))
    with pytest.raises(DataError, match="has 3 labels but the scan has 2 points"):
        writer.add("b", np.zeros(3, dtype=np.int64))
    with pytest.raises(DataError, match="1 of 2 scans of mini_val have no prediction"):
        writer.finish()
    assert (
        not (out / "mini_val" / "submission.json").exists()
        and not (out / "lidarseg" / "mini_val" / "c_lidarseg.bin").exists()
    )
    writer.add("b", np.array([9, 1]))
    assert writer.finish() == out
    assert json.loads((out / "mini_val" / "submission.json").read_text())["meta"]["use_external"] is True
    back = read_nuscenes_submission(out, "mini_val", ["a", "b"])
    assert back["a"].tolist() == [0, 15, 3] and back["b"].tolist() == [9, 1]
    with pytest.raises(DataError, match="not in the val eval set"):  # the batch writer checks before writing
        write_nuscenes_submission(
            tmp_path / "x", "val", {"a": np.zeros(3, int), "z": np.zeros(1, int)}, expected={"a": 3}
        )
    assert not (tmp_path / "x").exists()
