"""``lidarseg export`` of a trained MinkUNet-18-W16 checkpoint, then ``lidarseg infer -c model.onnx`` in a
fresh venv without torch: the same labels as ``lidarseg infer -c last.pt`` on the real scans (>= 99.9 %)."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import onnx
from helpers import KITTI_SEQ, kitti_scan, run_cli


def test_export_check_and_torch_free_infer(
    tmp_path: Path, torchless_venv: Path, minkunet_ckpt: Path, minkunet_kitti_labels: Path
) -> None:
    ckpt = minkunet_ckpt  # tests/conftest.py: 2 steps of ``lidarseg train``, shared with other tests
    model = tmp_path / "model.onnx"
    proc = run_cli("export", "-c", str(ckpt), "-o", str(model), "--check", str(kitti_scan(0)), "--json")
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert doc["check"]["max_rel"] <= 1e-4 and doc["check"]["agreement"] >= 0.999, doc["check"]
    meta = {p.key: p.value for p in onnx.load(str(model)).metadata_props}
    assert meta["lidarseg.checkpoint_sha256"] == doc["checkpoint_sha256"]
    assert json.loads(meta["lidarseg.voxel_size"]) == [0.4] * 3
    assert len(json.loads(meta["lidarseg.class_names"])) == 19 and json.loads(meta["lidarseg.train_to_raw"])
    assert json.loads(meta["lidarseg.preprocess"])["kind"] == "voxel"
    ref = minkunet_kitti_labels  # tests/conftest.py: ``lidarseg infer -c last.pt`` on the real sequence
    out = tmp_path / "onnx"
    env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "PYTHONPATH")}
    env["PATH"] = f"{torchless_venv}{os.pathsep}{env['PATH']}"
    code = (
        "import runpy, sys; sys.argv = ['lidarseg', *sys.argv[1:]]\n"
        "try:\n    runpy.run_module('lidarseg_cli', run_name='__main__')\n"
        "finally:\n    assert 'torch' not in sys.modules, 'torch was imported'"
    )
    proc = subprocess.run(
        [str(torchless_venv / "python"), "-c", code, "infer", "-c", str(model), str(KITTI_SEQ), "-o", str(out)],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    labels = sorted(ref.glob("*.label"))
    assert len(labels) == 3, labels
    for a in labels:
        b = out / "sequences" / "00" / "predictions" / a.name
        la, lb = np.fromfile(a, dtype=np.uint32), np.fromfile(b, dtype=np.uint32)
        assert la.shape == lb.shape and (la == lb).mean() >= 0.999, a.name


def test_a_model_without_the_capability_exits_3_naming_the_exportable_families(tmp_path: Path) -> None:
    """The example plugin's ``pointmlp`` declares no ONNX export: one line, exit 3."""
    sets = [
        "train.iterations=1",
        "train.batch_size=1",
        "train.val_interval=1",
        f'dataset.root="{tmp_path / "syn"}"',
        "dataset.synthetic.train_scans=1",
        "dataset.synthetic.val_scans=1",
        "dataset.synthetic.test_scans=0",
    ]
    args = ["train", "-p", "example-pointmlp", *[a for s in sets for a in ("--set", s)], "-w", str(tmp_path / "w")]
    assert run_cli(*args, "--device", "cpu", cwd=tmp_path).returncode == 0
    proc = run_cli("export", "-c", str(tmp_path / "w" / "last.pt"), "-o", str(tmp_path / "m.onnx"))
    assert proc.returncode == 3, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "pointmlp" in lines[0], proc.stderr
    for family in ("minkunet", "spvcnn", "cylinder3d", "polarnet", "cenet", "frnet"):
        assert family in lines[0], lines[0]
    assert not (tmp_path / "m.onnx").exists()
