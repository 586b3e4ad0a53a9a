"""Global transforms on a real scan: geometry, labels travelling with points, dtypes, seeding."""

from __future__ import annotations

import math

import numpy as np
import pytest
from aughelpers import check_travel, tagged
from hypothesis import given, settings
from hypothesis import strategies as st

from lidarseg_cli.augmentations.base import Scan
from lidarseg_cli.augmentations.global_transforms import (
    PointSample,
    RandomFlip,
    RandomRotate,
    RandomScale,
    RandomTranslate,
)
from lidarseg_cli.errors import ConfigError

ALL = [RandomFlip(), RandomRotate(), RandomScale(), RandomTranslate(), PointSample()]


@pytest.mark.parametrize("transform", ALL, ids=lambda t: type(t).__name__)
def test_labels_travel_and_seeded_runs_are_identical(scans, transform) -> None:
    scan = tagged(scans[0], 0)
    out = Scan(*transform(*scan, np.random.default_rng(7)))
    check_travel(out, [scan])
    again = Scan(*transform(*scan, np.random.default_rng(7)))
    for a, b in zip(out, again, strict=True):
        np.testing.assert_array_equal(a, b)
    assert scan.points.flags.writeable is False or not np.shares_memory(out.points, scan.points)


@given(seed=st.integers(0, 2**32 - 1))
@settings(max_examples=20, deadline=None)
def test_rotation_keeps_radius_and_height_and_stays_in_range(scans, seed) -> None:
    pts = scans[0].points[::50]
    lo, hi = -math.pi / 4, math.pi / 4
    out, _, _ = RandomRotate((lo, hi))(pts, None, None, np.random.default_rng(seed))
    np.testing.assert_allclose(np.hypot(out[:, 0], out[:, 1]), np.hypot(pts[:, 0], pts[:, 1]), rtol=1e-5, atol=1e-4)
    np.testing.assert_array_equal(out[:, 2:], pts[:, 2:])
    far = np.hypot(pts[:, 0], pts[:, 1]) > 5
    delta = np.mod(np.arctan2(out[far, 1], out[far, 0]) - np.arctan2(pts[far, 1], pts[far, 0]) + math.pi, 2 * math.pi)
    delta -= math.pi
    assert np.ptp(delta) < 1e-3  # one rigid angle for every point
    assert lo - 1e-4 <= float(np.median(delta)) <= hi + 1e-4


@given(seed=st.integers(0, 2**32 - 1))
@settings(max_examples=20, deadline=None)
def test_flip_negates_x_and_or_y_only(scans, seed) -> None:
    pts = scans[1].points[::50]
    out, _, _ = RandomFlip()(pts, None, None, np.random.default_rng(seed))
    for axis in (0, 1):
        assert np.array_equal(out[:, axis], pts[:, axis]) or np.array_equal(out[:, axis], -pts[:, axis])
    np.testing.assert_array_equal(out[:, 2:], pts[:, 2:])


def test_flip_probabilities_are_independent_halves() -> None:
    pts = np.array([[1.0, 1.0, 0.0, 0.0]], dtype=np.float32)
    rng = np.random.default_rng(0)
    signs = np.array([RandomFlip()(pts, None, None, rng)[0][0, :2] for _ in range(2000)])
    assert 0.45 < (signs[:, 0] < 0).mean() < 0.55 and 0.45 < (signs[:, 1] < 0).mean() < 0.55
    assert 0.2 < ((signs[:, 0] < 0) & (signs[:, 1] < 0)).mean() < 0.3
    never = RandomFlip(p_x=0.0, p_y=0.0)(pts, None, None, rng)[0]
    np.testing.assert_array_equal(never, pts)


@given(seed=st.integers(0, 2**32 - 1))
@settings(max_examples=20, deadline=None)
def test_scale_is_one_factor_in_range(scans, seed) -> None:
    pts = scans[0].points[::50]
    out, _, _ = RandomScale()(pts, None, None, np.random.default_rng(seed))
    far = np.abs(pts[:, :3]) > 1
    ratio = out[:, :3][far] / pts[:, :3][far]
    assert np.ptp(ratio) < 1e-5 and 0.95 - 1e-6 <= ratio.mean() <= 1.05 + 1e-6
    np.testing.assert_array_equal(out[:, 3], pts[:, 3])


def test_translation_is_one_gaussian_shift_per_axis(scans) -> None:
    pts = scans[0].points[::100]
    rng = np.random.default_rng(3)
    shifts = []
    for _ in range(400):
        out, _, _ = RandomTranslate()(pts, None, None, rng)
        d = out[:, :3].astype(np.float64) - pts[:, :3]
        assert np.ptp(d, axis=0).max() < 1e-4
        shifts.append(d[0])
    std = np.std(shifts, axis=0)
    assert np.all((std > 0.08) & (std < 0.12)), std


@given(seed=st.integers(0, 2**32 - 1))
@settings(max_examples=20, deadline=None)
def test_point_sample_keeps_90_to_100_percent_in_order(scans, seed) -> None:
    scan = tagged(scans[2], 0)
    out = Scan(*PointSample()(*scan, np.random.default_rng(seed)))
    _, idx = check_travel(out, [scan])
    n = scan.points.shape[0]
    assert 0.9 * n - 1 <= idx.shape[0] <= n
    assert np.all(np.diff(idx) > 0)  # a subset, in the original order, no duplicates


def test_bad_params_are_config_errors() -> None:
    with pytest.raises(ConfigError):
        RandomScale((0.0, 1.0))
    with pytest.raises(ConfigError):
        PointSample((0.5, 1.5))
    with pytest.raises(ConfigError):
        RandomTranslate((0.1, 0.1))
    with pytest.raises(ConfigError):
        RandomFlip(p_x=2.0)
