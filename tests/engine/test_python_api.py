"""The Python API (``lidarseg_cli.load``) gives the labels of ``lidarseg infer`` on the real SemanticKITTI scans.

A MinkUNet-18-W16 checkpoint trained for 2 steps by ``lidarseg train`` (``minkunet_ckpt`` of tests/conftest.py,
shared with the CLI, ONNX and Rerun tests); ``lidarseg infer`` then labels the 3 real scans through the CLI,
in both formats, and every API call must return exactly the arrays of its files.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import KITTI_SEQ, kitti_scan, require_test_data, run_cli, train_on_kitti

import lidarseg_cli
from lidarseg_cli.api import Inferencer
from lidarseg_cli.datasets.semantickitti import INFO
from lidarseg_cli.errors import DataError, UsageError

SCANS = 3


@pytest.fixture(scope="module")
def ckpt(minkunet_ckpt: Path) -> Path:
    return minkunet_ckpt  # tests/conftest.py: trained once per session


@pytest.fixture(scope="module")
def infer_out(ckpt: Path, minkunet_kitti_labels: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """``lidarseg infer`` on the real sequence through the CLI: raw ``.label`` files (``minkunet_kitti_labels``
    of tests/conftest.py, shared with the ONNX test) and ``.npy`` train ids."""
    require_test_data(KITTI_SEQ)
    out = tmp_path_factory.mktemp("infer_npy")
    proc = run_cli("infer", "-c", str(ckpt), str(KITTI_SEQ), "-o", str(out), "--format", "npy", "--device", "cpu")
    assert proc.returncode == 0, proc.stderr
    return {"label": minkunet_kitti_labels, "npy": out / "sequences" / "00" / "predictions"}


@pytest.fixture(scope="module")
def seg(ckpt: Path) -> Inferencer:
    return lidarseg_cli.load(ckpt, device="cpu")


def test_labels_equal_infer_on_the_real_scans(seg: Inferencer, infer_out: dict[str, Path]) -> None:
    for i in range(SCANS):
        scan = kitti_scan(i)
        raw = np.fromfile(infer_out["label"] / f"{i:06d}.label", dtype=np.uint32)
        train = np.load(infer_out["npy"] / f"{i:06d}.npy")
        points = np.fromfile(scan, dtype=np.float32).reshape(-1, 4)
        assert raw.shape == (points.shape[0],) and len(np.unique(train)) > 1  # a real, non-constant prediction
        by_file = seg.predict_file(scan, ids="raw")
        assert by_file.dtype == np.uint32
        np.testing.assert_array_equal(by_file, raw)
        by_points = seg.predict(points)
        assert by_points.dtype == np.uint8
        np.testing.assert_array_equal(by_points, train)
        np.testing.assert_array_equal(seg.predict(points.astype(np.float64), ids="raw"), raw)  # any float array


def test_class_names_palette_and_errors(seg: Inferencer, tmp_path: Path) -> None:
    assert seg.class_names == tuple(INFO.class_names) and seg.num_classes == 19 and seg.ignore_index == 255
    assert seg.palette is not None and seg.palette.shape == (19, 3)
    np.testing.assert_array_equal(seg.palette, INFO.palette)
    assert seg.device == "cpu" and "minkunet" in repr(seg)
    points = np.fromfile(kitti_scan(0), dtype=np.float32).reshape(-1, 4)
    with pytest.raises(UsageError, match=r"\(N, 4\) array"):
        seg.predict(points[:, :3])
    with pytest.raises(UsageError, match="ids='nope' is not supported"):
        seg.predict(points, ids="nope")  # type: ignore[arg-type]
    with pytest.raises(UsageError, match="is not a file"):
        seg.predict_file(KITTI_SEQ)
    with pytest.raises(UsageError, match="not a supported scan or point-cloud file"):
        (tmp_path / "x.xyz").write_text("1 2 3\n")
        seg.predict_file(tmp_path / "x.xyz")


def test_nonfinite_points_follow_infers_rule(seg: Inferencer, ckpt: Path, tmp_path: Path) -> None:
    points = np.fromfile(kitti_scan(1), dtype=np.float32).reshape(-1, 4).copy()
    bad = np.array([0, 17, 5000, points.shape[0] - 1])
    points[bad[:2], 0] = np.nan
    points[bad[2:], 2] = np.inf
    scan = tmp_path / "missing.bin"
    points.tofile(scan)
    for fmt in ("label", "npy"):
        proc = run_cli(
            "infer", "-c", str(ckpt), str(scan), "-o", str(tmp_path / fmt), "--format", fmt, "--device", "cpu"
        )
        assert proc.returncode == 0 and "4 point(s) with NaN or infinite coordinates" in proc.stderr, proc.stderr
    raw = np.fromfile(tmp_path / "label" / "missing.label", dtype=np.uint32)
    train = np.load(tmp_path / "npy" / "missing.npy")
    np.testing.assert_array_equal(seg.predict(points, ids="raw"), raw)
    np.testing.assert_array_equal(seg.predict_file(scan), train)
    assert (raw[bad] == 0).all() and (train[bad] == 255).all()
    strict = lidarseg_cli.load(ckpt, device="cpu", strict=True)
    with pytest.raises(DataError, match="4 point\\(s\\) with NaN or infinite"):
        strict.predict(points)
    with pytest.raises(DataError, match="NaN or infinite"):
        strict.predict_file(scan)


def test_tta_and_sensor_options(seg: Inferencer, ckpt: Path) -> None:
    points = np.fromfile(kitti_scan(2), dtype=np.float32).reshape(-1, 4)[::4]  # TTA: 36 passes, on 31k points
    plain = seg.predict(points)
    assert seg.predict(points, tta=False).tobytes() == plain.tobytes()
    with_tta = seg.predict(points, tta=True)
    assert with_tta.shape == plain.shape and with_tta.dtype == np.uint8
    with pytest.warns(UserWarning, match="--sensor vlp16 is ignored: minkunet is a voxel model"):
        other = lidarseg_cli.load(ckpt, device="cpu", sensor="vlp16")
    assert other.sensor == {"applied": False, "reason": "minkunet is a voxel model"}
    np.testing.assert_array_equal(other.predict(points), plain)


def test_plain_python_process(ckpt: Path, infer_out: dict[str, Path]) -> None:
    """``python -c`` importing only ``lidarseg_cli``: torch-free import, then the labels of ``infer``."""
    code = f"""
import json, sys
import numpy as np
import lidarseg_cli
torch_at_import = "torch" in sys.modules
seg = lidarseg_cli.load({str(ckpt)!r}, device="cpu")
scans = [{", ".join(repr(str(kitti_scan(i))) for i in range(SCANS))}]
raw = [seg.predict_file(s, ids="raw").tolist() for s in scans]
train = [seg.predict(np.fromfile(s, dtype=np.float32).reshape(-1, 4)).tolist() for s in scans]
cli = sorted(m for m in sys.modules if m.startswith("lidarseg_cli.cli"))
print(json.dumps({{"torch_at_import": torch_at_import, "cli": cli, "raw": raw, "train": train,
                  "classes": list(seg.class_names), "palette": seg.palette.tolist()}}))
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=ckpt.parent)
    assert proc.returncode == 0, proc.stderr
    res = json.loads(proc.stdout)
    assert res["torch_at_import"] is False and res["cli"] == []
    assert res["classes"] == list(INFO.class_names) and res["palette"] == INFO.palette.tolist()
    for i in range(SCANS):
        raw = np.fromfile(infer_out["label"] / f"{i:06d}.label", dtype=np.uint32)
        np.testing.assert_array_equal(np.asarray(res["raw"][i], dtype=np.uint32), raw)
        np.testing.assert_array_equal(
            np.asarray(res["train"][i], dtype=np.uint8), np.load(infer_out["npy"] / f"{i:06d}.npy")
        )


def test_a_plugin_model_through_the_api_with_tiled_inference(tmp_path: Path) -> None:
    """The example plugin's ``tinyvoxel`` (declares tiling) trained by the CLI: the API's labels equal
    ``infer``'s, also when ``eval.max_voxels`` makes both tile the scan."""
    require_test_data(KITTI_SEQ)
    ckpt = train_on_kitti(tmp_path, "model.family=tinyvoxel", "model.variant=base", "eval.max_voxels=4000")
    out = tmp_path / "pred"
    proc = run_cli("infer", "-c", str(ckpt), str(kitti_scan(0)), "-o", str(out), "--format", "npy", "--device", "cpu")
    assert proc.returncode == 0, proc.stderr
    plugin = lidarseg_cli.load(ckpt, device="cpu")
    assert "tinyvoxel" in repr(plugin)
    labels = np.load(out / "sequences" / "00" / "predictions" / "000000.npy")
    assert len(np.unique(labels)) >= 1 and labels.shape[0] == np.fromfile(kitti_scan(0), np.float32).size // 4
    np.testing.assert_array_equal(plugin.predict_file(kitti_scan(0)), labels)
