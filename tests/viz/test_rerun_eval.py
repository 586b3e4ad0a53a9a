"""``eval --corruptions`` end to end on the real scans (clean = plain eval, pre-made sets) and ``--rerun``
recordings read back with the Rerun SDK."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import KITTI_SEQ, require_test_data

from lidarseg_cli.cli.app import main
from lidarseg_cli.datasets.semantickitti import INFO

SEQ = require_test_data(KITTI_SEQ)


def run_json(capsys: pytest.CaptureFixture[str], args: list[str]) -> dict:
    capsys.readouterr()
    code = main([*args, "--json"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    return json.loads(captured.out)


@pytest.fixture(scope="module")
def checkpoint(minkunet_ckpt: Path) -> Path:
    """MinkUNet-18-W16 after 2 steps of ``lidarseg train`` on the real scans (tests/conftest.py, shared)."""
    return minkunet_ckpt


@pytest.fixture
def one_scan_root(tmp_path: Path) -> Path:
    """A SemanticKITTI root holding only scan 000000 of the real sample (with its labels): the 14 evaluations
    of the corruptions test below run on one scan instead of three."""
    seq = tmp_path / "one-scan" / "sequences" / "00"
    for folder, name in (("velodyne", "000000.bin"), ("labels", "000000.label")):
        (seq / folder).mkdir(parents=True)
        shutil.copyfile(SEQ / folder / name, seq / folder / name)
    return tmp_path / "one-scan"


def test_eval_corruptions_clean_equals_plain_eval_and_premade_sets(
    checkpoint: Path, one_scan_root: Path, tmp_path: Path, capsys
) -> None:
    seq = one_scan_root / "sequences" / "00"
    base = ["eval", "-c", str(checkpoint), "--device", "cpu", "--set", f"dataset.root={json.dumps(str(one_scan_root))}"]
    plain = run_json(capsys, base)
    labelled = INFO.map_labels(np.fromfile(seq / "labels" / "000000.label", dtype=np.uint32)) != 255
    assert plain["num_points"] == int(labelled.sum())  # the one scan of --set dataset.root
    assert plain["miou"] > 0  # so that the RR below is a real ratio
    doc = run_json(capsys, [*base, "--corruptions", "beam_missing,fog", "--severities", "1,3"])
    assert doc["schema"] == "lidarseg.robustness/1" and doc["clean_miou"] == plain["miou"]
    assert doc["mce"] is None and "baseline" in doc["ce_note"] and doc["severities"] == [1, 3]
    for entry in doc["corruptions"].values():
        assert set(entry["miou"]) == {"1", "3"}
        assert entry["rr"] == pytest.approx(sum(entry["miou"].values()) / (2 * doc["clean_miou"]))
    # its own baseline: CE 1 everywhere
    (tmp_path / "base.json").write_text(json.dumps(doc))
    again = run_json(capsys, [*base, "--corruptions", "beam_missing,fog", "--severities", "1,3",
                              "--baseline", str(tmp_path / "base.json")])  # fmt: skip
    assert again["mce"] == pytest.approx(1.0) and again["corruptions"] == {
        n: {**e, "ce": pytest.approx(1.0)} for n, e in doc["corruptions"].items()
    }
    # a fake pre-made tree in the SemanticKITTI-C layout holding the clean files: every cell = clean
    root = tmp_path / "SemanticKITTI-C"
    light = root / "beam_missing" / "light"
    shutil.copytree(seq / "velodyne", light / "velodyne")
    shutil.copytree(seq / "labels", light / "labels")
    shutil.copytree(seq / "velodyne", root / "fog" / "light" / "velodyne")  # no labels: the clean ones fit
    pre = run_json(capsys, [*base, "--corruptions", "beam_missing,fog", "--severities", "1",
                            "--corrupted-root", str(root)])  # fmt: skip
    assert pre["protocol"]["source"] == "pre-made"
    assert pre["corruptions"]["beam_missing"]["miou"]["1"] == pytest.approx(plain["miou"])
    assert pre["corruptions"]["fog"]["miou"]["1"] == pytest.approx(plain["miou"])
    capsys.readouterr()
    assert main([*base, "--corruptions", "snow", "--severities", "1", "--corrupted-root", str(root)]) == 4
    assert "has no snow/light folder" in capsys.readouterr().err
    assert main([*base, "--corruptions", "smog"]) == 2
    assert "unknown corruption smog" in capsys.readouterr().err


def read_points(path: Path) -> dict[str, dict[str, np.ndarray]]:
    """``{entity: {"class_ids": …, "positions": …}}`` of every Points3D in the recording, via the SDK."""
    import rerun as rr

    out: dict[str, dict[str, np.ndarray]] = {}
    with rr.server.Server(datasets={"rec": [str(path)]}) as server:
        client = server.client()  # kept alive until the table is read
        frame = client.get_dataset("rec").reader(index="scan")
        table = frame.to_arrow_table()
    for name in table.column_names:
        if ":Points3D:" not in name:
            continue
        entity, _, component = name.partition(":Points3D:")
        values = [v for v in table.column(name).to_pylist() if v is not None]
        if component in ("class_ids", "positions") and values:
            out.setdefault(entity, {})[component] = np.asarray(values[0])
    return out


def test_eval_rerun_recording_reads_back(checkpoint: Path, tmp_path: Path, capsys) -> None:
    pytest.importorskip("rerun", reason="rerun-sdk (lidarseg[viz]) is not installed")
    out = tmp_path / "eval.rrd"
    base = ["eval", "-c", str(checkpoint), "--device", "cpu"]
    assert main([*base, "--rerun", str(out), "--rerun-scans", "1", "--corruptions", "cross_sensor",
                 "--severities", "3", "--json"]) == 0  # fmt: skip
    entities = read_points(out)
    points = np.fromfile(SEQ / "velodyne" / "000000.bin", dtype=np.float32).reshape(-1, 4)
    truth = INFO.map_labels(np.fromfile(SEQ / "labels" / "000000.label", dtype=np.uint32))
    clean = entities["/scans/00_000000/prediction"]
    assert clean["positions"].shape == (points.shape[0], 3) and np.allclose(clean["positions"], points[:, :3])
    assert np.array_equal(entities["/scans/00_000000/ground_truth"]["class_ids"], truth)
    pred = clean["class_ids"]
    assert pred.max() < len(INFO.class_names)
    errors = entities.get("/scans/00_000000/error", {}).get("positions", np.zeros((0, 3)))
    assert errors.shape[0] == int(((truth != 255) & (truth != pred)).sum())
    corrupted = entities["/corrupted/cross_sensor/3/00_000000/prediction"]
    assert 0 < corrupted["positions"].shape[0] < points.shape[0] // 4  # 16 of 64 beams, every other point


def test_infer_rerun_recording_reads_back(checkpoint: Path, tmp_path: Path) -> None:
    """``infer --rerun``: one entity per scan, every point with the class id ``infer`` wrote."""
    pytest.importorskip("rerun", reason="rerun-sdk (lidarseg[viz]) is not installed")
    out, rec = tmp_path / "pred", tmp_path / "infer.rrd"
    scans = [SEQ / "velodyne" / f"{i:06d}.bin" for i in (0, 1)]
    args = ["infer", "-c", str(checkpoint), *map(str, scans), "-o", str(out), "--format", "npy", "--rerun", str(rec)]
    assert main([*args, "--device", "cpu"]) == 0
    entities = read_points(rec)
    for scan in scans:
        written = np.load(out / "sequences" / "00" / "predictions" / f"{scan.stem}.npy")
        logged = entities[f"/scans/00_{scan.stem}/prediction"]
        assert logged["positions"].shape == (written.shape[0], 3)
        np.testing.assert_array_equal(logged["class_ids"], written)


def test_missing_rerun_sdk_is_one_line_exit_2(checkpoint: Path, tmp_path: Path, capsys, monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "rerun", None)  # import rerun -> ImportError
    capsys.readouterr()
    assert main(["eval", "-c", str(checkpoint), "--device", "cpu", "--rerun", str(tmp_path / "x.rrd")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "lidarseg[viz]" in err[0] and not (tmp_path / "x.rrd").exists()
    scan = str(SEQ / "velodyne" / "000000.bin")
    assert (
        main(["infer", "-c", str(checkpoint), scan, "-o", str(tmp_path / "p"), "--rerun", str(tmp_path / "y.rrd")]) == 2
    )
    assert "lidarseg[viz]" in capsys.readouterr().err and not (tmp_path / "p").exists()
