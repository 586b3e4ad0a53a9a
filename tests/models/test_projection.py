"""Range-image projection: nearest point wins, every point has an in-image pixel (real scan + properties)."""

from __future__ import annotations

import math
from functools import cache

import numpy as np
import pytest
import torch
from helpers import KITTI_SEQ, require_test_data
from hypothesis import given, settings
from hypothesis import strategies as st

from lidarseg_cli.transforms.projection import (
    SENSOR_MEANS,
    SENSOR_STDS,
    frustum_index,
    pixel_coordinates,
    pixel_labels,
    range_projection,
)

SCANS = require_test_data(KITTI_SEQ)


@cache
def _scan(i: int = 0) -> np.ndarray:
    return np.fromfile(SCANS / "velodyne" / f"{i:06d}.bin", dtype=np.float32).reshape(-1, 4)


def _check_nearest_wins(xyz: np.ndarray, intensity: np.ndarray, h: int, w: int, up: float, down: float) -> None:
    r = range_projection(xyz, intensity, h, w, up, down)
    n = xyz.shape[0]
    px, py = r.px.numpy(), r.py.numpy()
    assert px.shape == py.shape == (n,)
    assert (px >= 0).all() and (px < w).all() and (py >= 0).all() and (py < h).all()
    depth = np.linalg.norm(xyz.astype(np.float64), axis=1)
    pixel = py * w + px
    # brute force: the minimum range per pixel, the lowest index among the points at that range
    best = np.full(h * w, np.inf)
    np.minimum.at(best, pixel, r.depth.numpy().astype(np.float64))
    owner = r.proj_index.numpy().reshape(-1)
    filled = np.zeros(h * w, dtype=bool)
    filled[pixel] = True
    assert np.array_equal(owner >= 0, filled) and np.array_equal(r.mask.numpy().reshape(-1), filled)
    own = owner[filled]
    assert np.array_equal(pixel[own], np.flatnonzero(filled))  # the owner sits in its pixel
    assert np.allclose(r.depth.numpy()[own], best[filled])  # ... and is the nearest there
    ties = [np.flatnonzero((pixel == p) & (r.depth.numpy() == best[p])).min() for p in np.flatnonzero(filled)[:200]]
    assert np.array_equal(own[:200], ties)
    assert np.allclose(r.depth.numpy(), depth, rtol=1e-5)
    # channels: normalised [range, x, y, z, i] of the owner, 0 where empty
    img = r.image.numpy().reshape(5, -1)
    raw = np.stack([depth, xyz[:, 0], xyz[:, 1], xyz[:, 2], intensity])[:, own]
    expected = (raw - np.array(SENSOR_MEANS)[:, None]) / np.array(SENSOR_STDS)[:, None]
    assert np.allclose(img[:, filled], expected, atol=1e-4)
    assert np.all(img[:, ~filled] == 0)
    assert np.allclose(r.proj_range.numpy().reshape(-1)[filled], best[filled], rtol=1e-6)
    assert np.all(r.proj_range.numpy().reshape(-1)[~filled] == -1)
    assert int(r.winners().sum()) == int(filled.sum())


@pytest.mark.parametrize("width", [512, 2048])
def test_real_scan_nearest_point_wins(width: int) -> None:
    p = _scan(0)
    _check_nearest_wins(p[:, :3], p[:, 3], 64, width, 3.0, -25.0)


def test_real_scan_fills_most_of_a_kitti_image() -> None:
    p = _scan(1)
    r = range_projection(p[:, :3], p[:, 3], 64, 2048, 3.0, -25.0)
    fill = r.mask.float().mean().item()
    assert 0.6 < fill < 0.95, fill  # HDL-64 at 2048 columns: most pixels hold a point, not all
    rows = torch.bincount(r.py, minlength=64)
    assert (rows > 0).all()  # the vertical fov spans all 64 rows


def test_hand_computed_pixels() -> None:
    xyz = torch.tensor([[10.0, 0.0, 0.0], [0.0, 10.0, 0.0], [-10.0, -1e-4, 0.0], [1.0, 0.0, 10.0], [1.0, 0, -10]])
    py, px, depth = pixel_coordinates(xyz, 64, 2048, 3.0, -25.0)
    # forward: yaw 0 → column W/2; pitch 0 → row ⌊(1 − 25/28)·64⌋ = 6
    assert (int(py[0]), int(px[0])) == (6, 1024)
    assert int(px[1]) == 512  # +y is yaw −π/2 → a quarter of the width
    assert int(px[2]) == 2047  # just below the −x axis wraps to the last column
    assert int(py[3]) == 0 and int(py[4]) == 63  # outside the vertical fov: clamped
    assert depth[0].item() == pytest.approx(10.0)
    assert math.isclose(float(frustum_index(xyz[:1], 64, 512, 3.0, -25.0, stride=2)[0]), 3 * 256 + 128)


@settings(max_examples=40, deadline=None)
@given(
    n=st.integers(1, 300),
    h=st.sampled_from([4, 8, 16]),
    w=st.sampled_from([8, 32]),
    seed=st.integers(0, 2**16),
    dup=st.booleans(),
)
def test_property_random_clouds(n: int, h: int, w: int, seed: int, dup: bool) -> None:
    rng = np.random.default_rng(seed)
    xyz = rng.normal(size=(n, 3)).astype(np.float32) * np.array([20, 20, 2], dtype=np.float32)
    if dup and n > 1:  # exact duplicates: equal ranges in one pixel, the lower index must win
        xyz[n // 2 :] = xyz[: n - n // 2]
    _check_nearest_wins(xyz, rng.random(n).astype(np.float32), h, w, 10.0, -30.0)


def test_pixel_labels_majority_vote() -> None:
    pixel = torch.tensor([0, 0, 0, 1, 1, 2, 3, 3])
    labels = torch.tensor([2, 2, 1, 255, 0, 255, 1, 0])
    got = pixel_labels(pixel, labels, num_pixels=5, num_classes=3)
    assert got.tolist() == [2, 0, 255, 0, 255]  # pixel 3: a tie goes to the lower class, 4: empty


def test_bad_fov_is_rejected() -> None:
    with pytest.raises(ValueError):
        pixel_coordinates(torch.zeros(2, 3), 64, 512, -25.0, 3.0)
