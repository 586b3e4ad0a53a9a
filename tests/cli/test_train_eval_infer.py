"""End to end on the real SemanticKITTI scans: train, eval, infer, profile through the CLI."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
from helpers import KITTI_SEQ, SEMANTICKITTI_ROOT, kitti_train_sets, require_test_data

from lidarseg_cli.cli.app import main
from lidarseg_cli.datasets.semantickitti import INFO
from lidarseg_cli.metrics.semantickitti_official import evaluate_predictions

REPO = Path(__file__).resolve().parents[2]
DATA = SEMANTICKITTI_ROOT
SEQ = require_test_data(KITTI_SEQ)

ITERATIONS = 16
"""Steps of the shared training run: enough to clear both learning checks with margin (seed 1, measured on
2 cores: last-6 / first-3 mean loss 0.42-0.43 against the 0.6 bound, val aAcc 0.58-0.65 against
majority + 0.2 = 0.48, the same with 1-4 threads and with both cores busy; 24 steps gave 0.36 and 0.71)."""


def data_overrides(iterations: int = ITERATIONS) -> list[str]:
    sets = [*kitti_train_sets(iterations), "train.checkpoint_interval=8", "train.log_interval=1"]
    return [arg for s in sets for arg in ("--set", s)]


def run_json(capsys: pytest.CaptureFixture[str], args: list[str]) -> dict:
    capsys.readouterr()
    code = main([*args, "--json"])
    out = capsys.readouterr().out
    assert code == 0, out
    return json.loads(out)  # exactly one JSON document on stdout


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> dict:
    work = tmp_path_factory.mktemp("train")
    args = ["train", "-p", "minkunet-18-w16", *data_overrides(), "-w", str(work), "--device", "cpu", "--json"]
    proc = subprocess.run([sys.executable, "-m", "lidarseg_cli", *args], capture_output=True, text=True, cwd=work)
    assert proc.returncode == 0, proc.stderr
    return {"work": work, "summary": json.loads(proc.stdout)}


def test_train_summary_and_learning_on_real_scans(trained: dict) -> None:
    summary, work = trained["summary"], trained["work"]
    assert summary["schema"] == "lidarseg.train/1"
    assert summary["steps"] == ITERATIONS
    assert set(summary["checkpoints"]) == {"last.pt", "best.pt"}
    records = [json.loads(line) for line in (work / "metrics.jsonl").read_text().splitlines()]
    losses = [r["loss"] for r in records if r["type"] == "train"]
    assert len(losses) == ITERATIONS
    assert np.mean(losses[-6:]) < 0.6 * np.mean(losses[:3])
    labels = np.concatenate([INFO.map_labels(np.fromfile(f, dtype=np.uint32)) for f in sorted(SEQ.glob("labels/*"))])
    labels = labels[labels != INFO.ignore_index]
    majority = np.bincount(labels).max() / labels.size
    assert summary["last_val"]["aacc"] > majority + 0.2


def test_eval_json_matches_the_official_evaluator_on_infer_output(
    trained: dict, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    ckpt = trained["work"] / "best.pt"
    ev = run_json(capsys, ["eval", "-c", str(ckpt), "--device", "cpu"])
    assert ev["schema"] == "lidarseg.eval/1"
    for key in ("miou", "miou_present", "macc", "aacc", "per_class", "present_classes", "num_points", "confusion"):
        assert key in ev
    assert ev["protocol"]["split"] == "val" and ev["protocol"]["convention"] == "semantickitti"
    assert ev["protocol"]["tta"] is False and len(ev["protocol"]["checkpoint_sha256"]) == 64
    confusion = np.array(ev["confusion"])
    assert confusion.shape == (19, 19) and confusion.sum() == ev["num_points"]
    assert ev["num_points"] == sum(
        int((INFO.map_labels(np.fromfile(f, dtype=np.uint32)) != 255).sum()) for f in SEQ.glob("labels/*")
    )
    assert ev["aacc"] == pytest.approx(np.trace(confusion) / confusion.sum())

    out = tmp_path / "preds"
    inf = run_json(capsys, ["infer", "-c", str(ckpt), str(SEQ), "--out", str(out), "--device", "cpu"])
    assert inf["schema"] == "lidarseg.infer/1" and inf["scans"] == 3
    for bin_file in sorted(SEQ.glob("velodyne/*.bin")):
        pred = out / "sequences" / "00" / "predictions" / f"{bin_file.stem}.label"
        assert pred.stat().st_size == bin_file.stat().st_size // 16 * 4  # one uint32 per point
        raw = np.fromfile(pred, dtype=np.uint32)
        assert set(np.unique(raw)) <= set(INFO.train_to_raw.tolist())  # raw ids, never train ids
    official = evaluate_predictions(DATA, out, ["00"])
    assert official.miou == pytest.approx(ev["miou"], abs=1e-9)
    for name, iou in official.iou.items():
        assert iou == pytest.approx(ev["per_class"][name] or 0.0, abs=1e-9)


def test_eval_table_and_dataset_root_override(
    trained: dict, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    capsys.readouterr()
    assert main(["eval", "-c", str(trained["work"] / "last.pt"), "--device", "cpu"]) == 0
    assert "mIoU (semantickitti)" in capsys.readouterr().out
    assert main(["eval", "-c", str(trained["work"] / "last.pt"), "--set", f'dataset.root="{tmp_path}"']) == 4


def test_infer_formats_submission_render_and_refusals(
    trained: dict, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    ckpt = str(trained["work"] / "last.pt")
    out = tmp_path / "sub"
    bins = sorted(SEQ.glob("velodyne/*.bin"))
    res = run_json(
        capsys,
        [
            "infer",
            "-c",
            ckpt,
            str(bins[0]),
            str(bins[1]),
            "-o",
            str(out),
            "--submission",
            "zip",
            "--render",
            str(tmp_path / "png"),
        ],
    )
    names = zipfile.ZipFile(res["submission"]).namelist()
    assert names[:3] == ["sequences/", "sequences/00/", "sequences/00/predictions/"]
    assert names[3:] == ["sequences/00/predictions/000000.label", "sequences/00/predictions/000001.label"]
    from PIL import Image

    assert Image.open(tmp_path / "png" / "00_000000.png").size == (800, 800)

    loose = tmp_path / "loose"
    loose.mkdir()
    (loose / "scan.bin").write_bytes(bins[2].read_bytes())
    res = run_json(
        capsys, ["infer", "-c", ckpt, str(loose / "scan.bin"), "-o", str(tmp_path / "npy"), "--format", "npy"]
    )
    assert res["outputs"][0]["points"] == bins[2].stat().st_size // 16
    ids = np.load(tmp_path / "npy" / "scan.npy")
    assert ids.dtype == np.uint8 and ids.size == bins[2].stat().st_size // 16 and ids.max() < 19

    # predictions may go into (a copy of) the data set, in the official layout, beside its untouched labels
    copy = tmp_path / "kitti"
    shutil.copytree(SEQ, copy / "sequences" / "00")
    res = run_json(capsys, ["infer", "-c", ckpt, str(copy / "sequences" / "00"), "-o", str(copy), "--device", "cpu"])
    assert res["outputs"][0]["output"] == str(copy / "sequences" / "00" / "predictions" / "000000.label")
    for truth in sorted((copy / "sequences" / "00" / "labels").iterdir()):
        assert truth.read_bytes() == (SEQ / "labels" / truth.name).read_bytes()


def test_tta_through_eval_and_infer(trained: dict, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ckpt = str(trained["work"] / "best.pt")
    views = [
        "--set",
        'eval.tta_flips=["none", "x"]',
        "--set",
        "eval.tta_rotations=[0.0, 0.5]",
        "--set",
        "eval.tta_scales=[1.0]",
    ]
    plain = run_json(capsys, ["eval", "-c", ckpt, "--device", "cpu"])
    ev = run_json(capsys, ["eval", "-c", ckpt, "--device", "cpu", "--tta", *views])
    assert ev["protocol"]["tta"] is True and ev["protocol"]["tta_views"] == 4
    assert ev["protocol"]["tta_time_multiple"] > 1.0
    assert ev["num_points"] == plain["num_points"]
    assert ev["confusion"] != plain["confusion"], "TTA views must change the prediction"
    out = tmp_path / "tta"
    inf = run_json(capsys, ["infer", "-c", ckpt, str(SEQ), "-o", str(out), "--tta", *views, "--device", "cpu"])
    assert inf["scans"] == 3
    for bin_file in sorted(SEQ.glob("velodyne/*.bin")):
        pred = out / "sequences" / "00" / "predictions" / f"{bin_file.stem}.label"
        assert pred.stat().st_size == bin_file.stat().st_size // 16 * 4


def test_checkpoint_errors_through_the_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["eval", "-c", str(tmp_path / "missing.pt")]) == 4
    assert main(["eval", "-c", str(tmp_path)]) == 4
    (tmp_path / "junk.pt").write_bytes(b"\0" * 100)
    assert main(["eval", "-c", str(tmp_path / "junk.pt")]) == 4
    assert "Traceback" not in capsys.readouterr().err
    # cuda:9 does not exist here (no CUDA, or fewer devices): a backend/device error, exit code 5
    assert main(["train", "-p", "minkunet-18-w16", "--device", "cuda:9", "-w", str(tmp_path / "w")]) == 5


def test_ctrl_c_saves_prints_resume_command_and_exits_130(tmp_path: Path) -> None:
    work = tmp_path / "w"
    args = ["train", "-p", "minkunet-18-w16", *data_overrides(200), "-w", str(work), "--device", "cpu"]
    proc = subprocess.Popen(
        [sys.executable, "-m", "lidarseg_cli", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    log = work / "metrics.jsonl"
    deadline = time.monotonic() + 300  # generous: shared CI machines can be very slow
    while time.monotonic() < deadline and not (log.is_file() and log.read_text().count("\n") >= 1):
        time.sleep(0.2)
    os.kill(proc.pid, signal.SIGINT)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 130, err
    assert "resume with: lidarseg train --preset minkunet-18-w16" in err and "--resume" in err
    from lidarseg_cli.engine.checkpoint import load_checkpoint

    assert load_checkpoint(work / "last.pt")["state"]["step"] >= 1
    assert out == ""


@pytest.mark.parametrize(
    ("preset", "expected"),
    [
        ("minkunet-18-w16", 5_435_235),
        ("minkunet-18-w20", 8_771_298),
        ("minkunet-18-w32", 21_723_315),
        ("minkunet-34-w32", 37_875_123),
        ("minkunet-50-w32", 31.78e6),
        ("minkunet-101-w32", 70.83e6),
    ],
)
def test_profile_parameter_counts(preset: str, expected: float, capsys: pytest.CaptureFixture[str]) -> None:
    res = run_json(capsys, ["profile", "-p", preset, "--params-only"])
    assert res["schema"] == "lidarseg.profile/1" and res["num_classes"] == 19 and res["family"] == "minkunet"
    if isinstance(expected, int):
        assert res["parameters"] == expected
    else:
        assert res["parameters"] == pytest.approx(expected, abs=0.005e6)
