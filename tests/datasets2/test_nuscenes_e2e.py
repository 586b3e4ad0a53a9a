"""nuScenes end to end through the CLI: prepare → train → eval → infer --submission nuscenes → the devkit.

A v1.0-mini dataroot in the official layout (all tables, lidarseg labels that follow the geometry, so a
few training steps learn something) is prepared, trained on, evaluated and predicted into a
submission by real ``python -m lidarseg_cli`` subprocesses; nuscenes-devkit's ``validate_submission``
accepts the folder and its ``LidarSegEval`` mIoU equals ``lidarseg eval``'s (nan-mean over present
classes) within 1e-6.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from helpers import run_cli
from nusc_helpers import make_dataroot

from lidarseg_cli.datasets import nuscenes
from lidarseg_cli.datasets.nuscenes_splits import SCENE_SPLITS

TRAIN, VAL = list(SCENE_SPLITS["mini_train"]), list(SCENE_SPLITS["mini_val"])
SAMPLES = 4  # key frames per scene: 32 training scans, 8 validation scans
ITERATIONS = 40


def street_labels(points: np.ndarray) -> np.ndarray:
    """Fine ids from the geometry, like the real scan's: ego, road, car, vegetation, man-made, terrain, noise."""
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    r = np.hypot(x, y)
    fine = np.full(len(points), 28, dtype=np.uint8)  # static.manmade
    fine[(z < -1.0) & (r < 15)] = 17  # vehicle.car
    fine[z < -1.5] = 24  # flat.driveable_surface
    fine[(z < -1.5) & (x < -2)] = 27  # flat.terrain
    fine[(z > 0.5) & (x < -10)] = 30  # static.vegetation
    fine[r < 1.2] = 31  # vehicle.ego (ignored)
    fine[(r > 40) & (z > 5)] = 0  # noise (ignored)
    return fine


def _json(args: list[str], env: dict[str, str], cwd: Path) -> dict:
    proc = run_cli(*args, "--json", env=env, cwd=cwd)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout)


def test_prepare_train_eval_submission_scored_by_the_devkit(tmp_path: Path, nusc_sample: Path, referee) -> None:
    data = make_dataroot(
        tmp_path / "nuscenes", "v1.0-mini", TRAIN + VAL, samples=SAMPLES, seed=11, points=(150, 300),
        labeller=street_labels,
    )  # fmt: skip
    root = data.root
    env = {"LIDARSEG_CACHE_DIR": str(tmp_path / "cache"), "OMP_NUM_THREADS": "1"}
    work, results = tmp_path / "run", tmp_path / "results"

    prep = _json(
        ["prepare", "nuscenes", "--root", str(root), "--version", "v1.0-mini",
         "--split", "train", "--scenes", ",".join(TRAIN), "--split", "val", "--scenes", ",".join(VAL)],
        env, tmp_path,
    )  # fmt: skip
    by_split = {r["split"]: r for r in prep["splits"]}
    assert by_split["train"]["scans"] == SAMPLES * len(TRAIN) and by_split["val"]["scans"] == SAMPLES * len(VAL)

    splits = f"dataset.splits={{train = {json.dumps(TRAIN)}, val = {json.dumps(VAL)}}}"
    sets = [
        'dataset.name="nuscenes"', f'dataset.root="{root}"', 'dataset.version="v1.0-mini"', splits,
        "dataset.voxel_size=0.2", f"train.iterations={ITERATIONS}", "train.batch_size=2", "train.lr=0.02",
        f"train.val_interval={ITERATIONS}", "train.log_interval=10", "train.seed=3",
        "augmentations=[]",  # 40 steps learn the geometric labels; the preset's rotations would slow that
    ]  # fmt: skip
    train = run_cli(
        "train", "-p", "minkunet-18-w16", *[a for s in sets for a in ("--set", s)], "-w", str(work),
        "--device", "cpu", "--json", env=env, cwd=tmp_path,
    )  # fmt: skip
    assert train.returncode == 0, train.stderr[-3000:]
    assert "reading raw files" not in train.stderr  # the prepared caches were fresh and used
    assert json.loads(train.stdout)["steps"] == ITERATIONS
    ckpt = str(work / "last.pt")

    ev = _json(["eval", "-c", ckpt, "--device", "cpu"], env, tmp_path)
    assert ev["protocol"]["convention"] == "nuscenes" and ev["num_scans"] == SAMPLES * len(VAL)
    truth = {t: nuscenes.INFO.map_labels(data.fine[t]) for s in VAL for t in data.scenes[s]}
    assert ev["num_points"] == sum(int((lab != 255).sum()) for lab in truth.values())
    assert len(ev["present_classes"]) >= 4  # a real confusion matrix: several classes in truth or prediction
    assert 0.7 < ev["aacc"] < 1.0 and ev["miou"] > 0.5, ev  # 40 steps learn most of the geometric labels

    assert run_cli("infer", "-c", ckpt, "--submission", "nuscenes", "--eval-set", "mini_val", "--root", str(root),
                   "-o", str(root / "results"), env=env, cwd=tmp_path).returncode == 2  # fmt: skip
    assert not (root / "results").exists()  # never written into the dataroot

    inf = _json(
        ["infer", "-c", ckpt, "--submission", "nuscenes", "--eval-set", "mini_val", "-o", str(results),
         "--device", "cpu"],
        env, tmp_path,
    )  # fmt: skip
    tokens = [t for s in VAL for t in data.scenes[s]]
    assert inf["scans"] == len(tokens) and inf["nuscenes"]["version"] == "v1.0-mini"
    assert [o["token"] for o in inf["outputs"]] == tokens
    meta = json.loads((results / "mini_val" / "submission.json").read_text())["meta"]
    assert meta == {"use_camera": False, "use_lidar": True, "use_radar": False, "use_map": False, "use_external": False}
    for token in tokens:
        ids = np.fromfile(results / "lidarseg" / "mini_val" / f"{token}_lidarseg.bin", dtype=np.uint8)
        assert ids.size == len(data.points[token]) and ids.min() >= 1 and ids.max() <= 16

    request = {"dataroot": str(root), "version": "v1.0-mini", "results": str(results), "eval_set": "mini_val"}
    answer = referee({"op": "evaluate", **request})
    assert answer["valid"], answer.get("error")
    assert answer["miou"] == pytest.approx(ev["miou"], abs=1e-6)
    for name in nuscenes.CLASS_NAMES:
        ours, theirs = ev["per_class"][name], answer["iou_per_class"][name]
        if theirs is None:
            assert ours is None or math.isnan(ours), name
        else:
            assert ours == pytest.approx(theirs, abs=1e-6), name
    assert any(v is None for v in answer["iou_per_class"].values())  # absent classes are skipped (nuScenes)

    # a rerun into the same folder: --use-external lands in the meta, stray files of other scans are reported
    (results / "lidarseg" / "mini_val" / f"{'0' * 32}_lidarseg.bin").write_bytes(b"\x01")
    again = run_cli("infer", "-c", ckpt, "--submission", "nuscenes", "--eval-set", "mini_val", "-o", str(results),
                    "--use-external", "--device", "cpu", env=env, cwd=tmp_path)  # fmt: skip
    assert again.returncode == 0, again.stderr[-3000:]
    assert "also holds 1 file(s) of scans outside mini_val" in " ".join(again.stderr.split())
    assert json.loads((results / "mini_val" / "submission.json").read_text())["meta"]["use_external"] is True
