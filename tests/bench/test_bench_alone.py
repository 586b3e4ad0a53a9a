"""``python -m lidarseg_cli.bench.alone``: one backend and precision alone in a process, with its floor."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from helpers import kitti_scan


@pytest.mark.parametrize("amp", [False, True])
def test_alone_reports_times_faults_and_the_floor(amp: bool) -> None:
    cmd = [sys.executable, "-m", "lidarseg_cli.bench.alone", "--model", "minkunet-18-w16", "--scan", str(kitti_scan(0))]
    cmd += ["--voxel-size", "0.6", "--steps", "2", "--threads", "1"] + (["--amp"] if amp else [])
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    doc = json.loads(proc.stdout)
    assert doc["schema"] == "lidarseg.bench-alone/1" and doc["backend"] == "native"
    assert doc["precision"] == ("amp-bfloat16" if amp else "float32")
    assert doc["model"]["parameters"] == 5_435_235 and doc["scan"]["points"] == 124_668
    assert doc["allocator"] == "keep-freed"  # what a training run has (lidarseg's entry point sets it)
    for kind in ("train", "infer"):
        stats = doc[kind]
        assert stats["runs"] == 2 and 0 < stats["min_s"] <= stats["median_s"] <= stats["max_s"]
        assert stats["kernel_s_median"] >= 0 and stats["minor_faults_median"] >= 0
    ceiling = doc["matmul_ceiling_gflops"]
    assert ceiling["used"] == max(ceiling["before"], ceiling["after"]) > 0
    floor = doc["floor"]
    assert floor["train_floor_s"] == pytest.approx(floor["train_gflop"] / ceiling["used"])
    assert floor["train_fraction"] == pytest.approx(floor["train_floor_s"] / doc["train"]["median_s"])
