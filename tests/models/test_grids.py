"""Cylindrical / polar grids: cell size, clamp-then-floor, offsets to the cell centre, voxels, votes."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from helpers import SEMANTICKITTI_ROOT, require_test_data
from hypothesis import given, settings
from hypothesis import strategies as st

from lidarseg_cli.transforms.grids import (
    CYLINDER3D_GRID,
    POLARNET_GRID,
    CylindricalGrid,
    cartesian_to_polar,
    grid_voxelize,
    majority_vote,
    polar_point_features,
)

SCAN = SEMANTICKITTI_ROOT / "sequences" / "00" / "velodyne" / "000000.bin"


def test_reference_grids_match_the_spec() -> None:
    assert CYLINDER3D_GRID.grid_size == (480, 360, 32)
    assert CYLINDER3D_GRID.min_bound == (0.0, -math.pi, -4.0) and CYLINDER3D_GRID.max_bound == (50.0, math.pi, 2.0)
    assert POLARNET_GRID.grid_size == (480, 360, 32)
    assert POLARNET_GRID.min_bound == (3.0, -math.pi, -3.0) and POLARNET_GRID.max_bound == (50.0, math.pi, 1.5)
    # cell size = range / (grid - 1), not range / grid
    assert CYLINDER3D_GRID.cell_size == pytest.approx((50 / 479, 2 * math.pi / 359, 6 / 31))
    assert POLARNET_GRID.cell_size == pytest.approx((47 / 479, 2 * math.pi / 359, 4.5 / 31))


def test_polar_coordinates() -> None:
    xyz = torch.tensor([[1.0, 0.0, 0.5], [0.0, 2.0, -1.0], [-3.0, 0.0, 0.0], [3.0, 4.0, 1.0]], dtype=torch.float64)
    polar = cartesian_to_polar(xyz)
    expected = [[1.0, 0.0, 0.5], [2.0, math.pi / 2, -1.0], [3.0, math.pi, 0.0], [5.0, math.atan2(4, 3), 1.0]]
    assert torch.allclose(polar, torch.tensor(expected, dtype=torch.float64))


def test_clamp_then_floor_on_a_hand_computed_grid() -> None:
    grid = CylindricalGrid((11, 5, 3), (0.0, -math.pi, 0.0), (10.0, math.pi, 2.0))  # ρ cells of 1 m, z of 1 m
    size = grid.cell_size
    assert size == pytest.approx((1.0, math.pi / 2, 1.0))
    xyz = torch.tensor(
        [
            [2.7, 0.0, 0.2],  # ρ 2.7 → 2, φ 0 → floor(π / (π/2)) = 2, z 0.2 → 0
            [0.0, -0.5, 1.999],  # φ = −π/2 → 1, z → 1
            [30.0, 0.0, 7.0],  # beyond ρ and z: clamped to the last cells
            [-0.001, -1e-9, -5.0],  # φ ≈ −π → 0; z below → 0
            [10.0, 0.0, 2.0],  # exactly on the upper bounds → the last cells (grid − 1)
        ]
    )
    cells = grid.partition(xyz).cells
    assert cells.tolist() == [[2, 2, 0], [0, 1, 1], [10, 2, 2], [0, 0, 0], [10, 2, 2]]


def test_offsets_point_to_the_cell_centre() -> None:
    grid = CylindricalGrid((11, 5, 3), (0.0, -math.pi, 0.0), (10.0, math.pi, 2.0))
    xyz = torch.tensor([[2.5, 0.0, 0.5], [2.7, 0.0, 0.2], [30.0, 0.0, 7.0]], dtype=torch.float64)
    g = grid.partition(xyz)
    assert torch.allclose(g.offsets[0], torch.tensor([0.0, -math.pi / 4, 0.0], dtype=torch.float64))
    assert torch.allclose(g.offsets[1], torch.tensor([0.2, -math.pi / 4, -0.3], dtype=torch.float64))
    # offsets use the unclamped coordinates (the reference): far points keep their true distance
    assert torch.allclose(g.offsets[2], torch.tensor([30.0 - 10.5, -math.pi / 4, 7.0 - 2.5], dtype=torch.float64))


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.tuples(st.floats(-80, 80), st.floats(-80, 80), st.floats(-6, 6)), min_size=1, max_size=40),
    st.sampled_from([CYLINDER3D_GRID, POLARNET_GRID, CylindricalGrid((7, 9, 4), (1.0, -1.0, -2.0), (8.0, 2.0, 1.0))]),
)
def test_partition_properties(points: list[tuple[float, float, float]], grid: CylindricalGrid) -> None:
    xyz = torch.tensor(points, dtype=torch.float64)
    g = grid.partition(xyz)
    hi = torch.tensor(grid.grid_size)
    assert bool((g.cells >= 0).all()) and bool((g.cells < hi).all())
    lo, size = torch.tensor(grid.min_bound, dtype=torch.float64), torch.tensor(grid.cell_size, dtype=torch.float64)
    centre = (g.cells + 0.5) * size + lo
    assert torch.allclose(centre + g.offsets, g.polar)
    inside = ((g.polar >= lo) & (g.polar <= torch.tensor(grid.max_bound, dtype=torch.float64))).all(dim=1)
    # inside the bounds a point lies in its cell: |offset| <= half a cell
    assert bool((g.offsets[inside].abs() <= size / 2 + 1e-9).all())


def test_point_features_and_bev_index() -> None:
    grid = CylindricalGrid((11, 5, 3), (0.0, -math.pi, 0.0), (10.0, math.pi, 2.0))
    points = torch.tensor([[2.7, 0.0, 0.2, 0.9], [0.0, -0.5, 1.5, 0.1]])
    g = grid.partition(points)
    feats = polar_point_features(points, g)
    assert feats.shape == (2, 9) and feats.dtype == torch.float32
    assert torch.allclose(feats[:, :3], g.polar) and torch.allclose(feats[:, 3:5], points[:, :2])
    assert torch.allclose(feats[:, 5], points[:, 3]) and torch.allclose(feats[:, 6:], g.offsets)
    flat = grid.bev_index(g.cells, torch.tensor([0, 1]))
    assert flat.tolist() == [2 * 5 + 2, 55 + 0 * 5 + 1]


def test_grid_voxelize_keeps_absolute_cells() -> None:
    cells = torch.tensor([[3, 1, 0], [0, 0, 2], [3, 1, 0], [0, 0, 2], [5, 5, 5]])
    vox = grid_voxelize(cells, torch.tensor([0, 0, 0, 1, 1]))
    assert vox.coords.tolist() == [[0, 0, 0, 2], [0, 3, 1, 0], [1, 0, 0, 2], [1, 5, 5, 5]]
    assert vox.inverse.tolist() == [1, 0, 1, 2, 3]
    assert vox.first.tolist() == [1, 0, 3, 4] and vox.counts.tolist() == [1, 2, 1, 1]


def test_majority_vote() -> None:
    inverse = torch.tensor([0, 0, 0, 1, 1, 2, 2, 2, 2, 3])
    labels = torch.tensor([4, 7, 7, 3, 9, 255, 255, 255, 1, 5])
    assert majority_vote(labels, inverse, 5).tolist() == [7, 3, 255, 5, -1]  # tie → smaller id; empty → -1


def test_real_scan_fits_the_cylinder3d_grid() -> None:
    require_test_data(SCAN)
    points = torch.from_numpy(np.fromfile(SCAN, dtype=np.float32).reshape(-1, 4))
    g = CYLINDER3D_GRID.partition(points)
    assert g.cells.dtype == torch.int64 and g.offsets.dtype == torch.float32
    assert bool((g.cells.min(0).values >= 0).all())
    assert (g.cells.max(0).values < torch.tensor(CYLINDER3D_GRID.grid_size)).all()
    vox = grid_voxelize(g.cells, None)
    assert 10_000 < vox.num_voxels < points.shape[0]
    assert torch.equal(vox.coords[vox.inverse, 1:].long(), g.cells)
