"""The built-in benchmark scan: deterministic, and sized like the real SemanticKITTI 00/000000."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from helpers import kitti_scan, run_cli

from lidarseg_cli.backends.native import backend
from lidarseg_cli.bench.scan import bench_scan, builtin_scan


def voxels_and_pairs(points: np.ndarray, voxel_size: float = 0.05) -> tuple[int, int]:
    """Occupied voxels and submanifold 3×3×3 neighbour pairs of a scan."""
    vox = backend.voxelize(torch.from_numpy(np.ascontiguousarray(points)), voxel_size)
    x = backend.sparse_tensor(vox.coords, torch.zeros(vox.coords.shape[0], 1))
    kernel_map = backend.kernel_map(x, (3, 3, 3), (1, 1, 1), (0, 0, 0), False)[0]
    return int(vox.coords.shape[0]), int(kernel_map.num_pairs)


def test_builtin_scan_is_within_25_percent_of_the_real_scan() -> None:
    real = np.fromfile(kitti_scan(0), dtype=np.float32).reshape(-1, 4)
    real_voxels, real_pairs = voxels_and_pairs(real)
    scan = builtin_scan()
    voxels, pairs = voxels_and_pairs(scan.points)
    assert abs(voxels / real_voxels - 1) <= 0.25, (voxels, real_voxels)
    assert abs(pairs / real_pairs - 1) <= 0.25, (pairs, real_pairs)
    beams = np.unique(np.round(np.degrees(np.arctan2(scan.points[:, 2], np.linalg.norm(scan.points[:, :2], axis=1)))))
    assert len(beams) > 20  # a spinning multi-beam sweep, not a blob


def test_builtin_scan_is_deterministic_and_named() -> None:
    a, b = builtin_scan(), builtin_scan()
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.raw, b.raw)
    assert a.builtin and a.name.startswith("builtin:synthetic-hdl64/") and a.points.dtype == np.float32
    second = builtin_scan(1)
    assert second.name != a.name and second.points.shape != a.points.shape


def test_a_scan_file_is_read_and_bad_files_are_one_line_errors(tmp_path) -> None:
    from lidarseg_cli.errors import DataError

    scan = bench_scan(kitti_scan(0))
    assert scan.points.shape == (124_668, 4) and scan.name == str(kitti_scan(0).resolve())
    with pytest.raises(DataError, match="not found"):
        bench_scan(tmp_path / "missing.bin")
    (tmp_path / "odd.bin").write_bytes(b"\0" * 10)
    with pytest.raises(DataError, match="multiple of 16"):
        bench_scan(tmp_path / "odd.bin")


def test_bench_ops_names_the_builtin_scan_by_default() -> None:
    proc = run_cli("bench-backend", "--ops", "subm_k3", "--dtypes", "float32", "--repeats", "1", "--warmup", "0",
                   "--voxel-size", "0.4", "--json")  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert doc["scan"] == builtin_scan().name and doc["points"] == builtin_scan().points.shape[0]
