"""The profiler engine: exact parameters, MACs from kernel-map pairs, per-layer times summing to the total."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import kitti_scan

from lidarseg_cli.bench.profile import profile_model
from lidarseg_cli.config.presets import resolve


@pytest.fixture(scope="module")
def small_scan(tmp_path_factory: pytest.TempPathFactory):
    """The real scan within 25 m."""
    path = tmp_path_factory.mktemp("scan") / "small.bin"
    pts = np.fromfile(kitti_scan(0), dtype=np.float32).reshape(-1, 4)
    pts[np.linalg.norm(pts[:, :2], axis=1) < 25].tofile(path)
    return path


def test_profile_minkunet34(small_scan) -> None:
    config = resolve("minkunet-34-w32").config
    doc = profile_model(config, small_scan, voxel_size=0.3, repeats=2, warmup=1)
    assert doc["parameters"] == 37_875_123
    timing = doc["timing"]
    assert 0.9 <= timing["coverage"] <= 1.1, timing
    assert abs(sum(layer["time_ms"] for layer in doc["layers"]) - timing["layers_sum_ms"]) < 1e-6
    convs = [layer for layer in doc["layers"] if layer["type"] == "Conv3d"]
    assert len(convs) > 50 and all(layer["pairs"] > 0 for layer in convs)
    first = convs[0]  # stem: 3³ subm 4 → 32 on the input voxels
    assert first["macs"] == first["pairs"] * 4 * 32
    assert first["pairs"] >= doc["scan"]["voxels"]  # the centre identity alone gives one pair per voxel
    assert doc["macs"] == sum(layer["macs"] for layer in doc["layers"])
    head = next(layer for layer in doc["layers"] if layer["name"] == "head")
    assert head["macs"] == doc["scan"]["voxels"] * 96 * 19
    assert doc["memory"]["train_step"]["peak_mb"] > 0
    assert doc["data"]["load_ms_per_scan"] > 0 and doc["data"]["model_forward_ms_per_scan"] > 0
    assert abs(sum(t["share"] for t in doc["by_type"].values()) - timing["coverage"]) < 1e-9
