"""``lidarseg bench-backend`` model mode on a tiny scan: every installed backend, parity, timings, plot."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
from helpers import kitti_scan, run_cli


@pytest.fixture(scope="module")
def tiny_scan(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small crop of the real scan (points within 15 m, every fourth)."""
    path = tmp_path_factory.mktemp("scan") / "tiny.bin"
    pts = np.fromfile(kitti_scan(0), dtype=np.float32).reshape(-1, 4)
    pts[np.linalg.norm(pts[:, :2], axis=1) < 15][::4].tofile(path)
    return path


def test_bench_backend_all_json_and_plot(tiny_scan: Path, tmp_path: Path) -> None:
    """Every installed backend in this one process (``--interleave``); the isolated default is tested below."""
    png = tmp_path / "bench.png"
    proc = run_cli(
        "bench-backend",
        "--all",
        "--interleave",
        "--model",
        "minkunet-18-w16",
        "--scan",
        str(tiny_scan),
        "--voxel-size",
        "0.3",
        "--repeats",
        "2",
        "--warmup",
        "1",
        "--amp",
        "--json",
        "--plot",
        str(png),
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    doc = json.loads(proc.stdout)
    assert doc["schema"] == "lidarseg.bench/1"
    assert doc["settings"]["interleaved"] and not doc["settings"]["isolated"]
    assert doc["model"]["parameters"] == 5_435_235
    assert doc["scan"]["voxels"] > 500
    rows = {(r["backend"], r["precision"]): r for r in doc["results"]}
    assert doc["results"][0]["backend"] == "native"  # the reference runs first, whatever the names sort to
    for row in doc["results"]:
        if row["available"]:  # every backend that ran is compared with native
            assert row["parity"]["reference"] == "native float32", row["backend"]
    native = rows[("native", "float32")]
    assert native["available"] and native["parity"]["max_abs"] == 0.0
    assert native["train"]["per_s"] > 0 and native["infer"]["per_s"] > 0 and native["train"]["runs"] == 2
    assert native["memory"]["train"]["peak_mb"] > 50
    assert rows[("native", "amp-bfloat16")]["parity"]["max_rel"] < 0.1  # bf16 against fp32: loose
    flops = doc["gemm_flops"]  # the floor: FLOPs from the pairs, the ceiling of the same run
    assert flops["train_gflop"] == pytest.approx(3 * flops["forward_gflop"]) and flops["forward_gflop"] > 0
    assert set(doc["matmul_ceiling_gflops"]) == {"float32", "bfloat16"}
    floor = native["floor"]
    assert floor["train_floor_s"] == pytest.approx(
        floor["train_gflop"] / doc["matmul_ceiling_gflops"]["float32"]["used"]
    )
    assert floor["train_fraction"] == pytest.approx(floor["train_floor_s"] / native["train"]["median_s"])
    assert (
        rows[("native", "amp-bfloat16")]["floor"]["ceiling_gflops"] == doc["matmul_ceiling_gflops"]["bfloat16"]["used"]
    )
    if importlib.util.find_spec("spconv") is not None:
        sp = rows[("spconv", "float32")]
        assert sp["available"], sp["reason"]
        assert sp["parity"]["max_rel"] <= 1e-4
        assert sp["train"]["per_s"] > 0 and sp["infer"]["per_s"] > 0
        amp = rows[("spconv", "amp-bfloat16")]
        assert not amp["available"] and "bfloat16" in amp["reason"]
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    from PIL import Image

    with Image.open(png) as img:
        assert img.size[0] >= 400 and img.size[1] >= 200


def test_bench_backend_runs_each_backend_and_precision_in_its_own_process(tiny_scan: Path) -> None:
    """The default: one ``bench.alone`` process per row, parity across processes, one floor per precision."""
    backends = ["-b", "native"] + (["-b", "spconv"] if importlib.util.find_spec("spconv") is not None else [])
    args = ["--model", "minkunet-18-w16", "--scan", str(tiny_scan), "--voxel-size", "0.4", *backends]
    proc = run_cli("bench-backend", *args, "--amp", "--repeats", "2", "--warmup", "0", "--json", timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    doc = json.loads(proc.stdout)
    assert doc["settings"]["isolated"] and not doc["settings"]["interleaved"]
    assert "own process" in proc.stderr and "native amp-bfloat16: train run 2/2" in proc.stderr  # child progress
    rows = {(r["backend"], r["precision"]): r for r in doc["results"]}
    native, bf16 = rows[("native", "float32")], rows[("native", "amp-bfloat16")]
    assert native["parity"]["max_abs"] == 0.0  # the same seeded weights in every process
    assert 0.0 < bf16["parity"]["max_rel"] < 0.1
    for row in (native, bf16):
        assert row["train"]["runs"] == 2 and row["infer"]["runs"] == 2
        assert row["train"]["kernel_s_median"] >= 0 and row["memory"]["train"]["peak_mb"] > 50
        assert row["allocator"] == "keep-freed"  # the child's policy, as a training run has it
        own = row["matmul_ceiling_gflops"]  # each process measured its own ceiling ...
        used = doc["matmul_ceiling_gflops"][row["precision"].removeprefix("amp-")]["used"]
        assert 0 < max(own["before"], own["after"]) <= used  # ... and the floor uses the run's highest
        assert row["floor"]["ceiling_gflops"] == used
        assert doc["gemm_flops"]["train_gflop"] > 0  # counted by the processes
        assert row["floor"]["train_gflop"] == pytest.approx(doc["gemm_flops"]["train_gflop"])
        assert row["floor"]["train_fraction"] == pytest.approx(row["floor"]["train_floor_s"] / row["train"]["median_s"])
    if importlib.util.find_spec("spconv") is not None:
        sp = rows[("spconv", "float32")]
        assert sp["available"] and sp["parity"]["max_rel"] <= 1e-4
        assert sp["native_fp32_speedup_over_this"]["train"] > 0
        assert not rows[("spconv", "amp-bfloat16")]["available"]


def test_bench_backend_table_and_ops_mode(tiny_scan: Path) -> None:
    proc = run_cli(
        "bench-backend",
        "--backend",
        "native",
        "--model",
        "minkunet-18-w16",
        "--scan",
        str(tiny_scan),
        "--voxel-size",
        "0.4",
        "--repeats",
        "1",
        "--warmup",
        "0",
        timeout=300,
        env={"COLUMNS": "200"},
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "native" in proc.stdout and "train it/s" in proc.stdout
    ops = run_cli(
        "bench-backend",
        "--ops",
        "subm_k3",
        "--dtypes",
        "float32",
        "--scan",
        str(tiny_scan),
        "--voxel-size",
        "0.3",
        "--repeats",
        "1",
        "--warmup",
        "0",
        "--json",
        timeout=300,
    )
    assert ops.returncode == 0, ops.stderr[-3000:]
    assert json.loads(ops.stdout)["schema"] == "lidarseg.bench-ops/1"


def test_unknown_backend_is_refused_cleanly(tiny_scan: Path) -> None:
    proc = run_cli("bench-backend", "--backend", "nope", "--scan", str(tiny_scan), "--model", "minkunet-18-w16")
    assert proc.returncode != 0
    assert "nope" in proc.stderr


def test_bench_backend_on_a_nuscenes_model(tiny_scan: Path) -> None:
    """A 16-class model: the random timing labels follow the model's classes (was an IndexError)."""
    args = ["--backend", "native", "--model", "minkunet-34-w32-nuscenes", "--scan", str(tiny_scan), "--interleave"]
    proc = run_cli("bench-backend", *args, "--voxel-size", "0.6", "--repeats", "1", "--warmup", "0", "--json")
    assert proc.returncode == 0, proc.stderr[-3000:]
    doc = json.loads(proc.stdout)
    assert doc["model"]["num_classes"] == 16
    assert doc["results"][0]["available"] and doc["results"][0]["train"]["per_s"] > 0
