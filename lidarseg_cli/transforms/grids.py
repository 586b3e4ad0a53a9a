"""Cylindrical (ρ, φ, z) partitions and the polar bird's-eye-view grid (Cylinder3D, PolarNet).

Convention (SPEC §2, the reference implementations): polar coordinates ``ρ = √(x² + y²)``,
``φ = atan2(y, x)``, ``z``; every coordinate is clamped into ``[min_bound, max_bound]``, shifted by
``min_bound`` and divided by the cell size ``(max_bound − min_bound) / (grid − 1)``, then floored.
So cell ``grid − 1`` only holds points on (or clamped to) the upper bound. Each point also carries
its offset to the centre of its cell, ``polar − ((cell + 0.5) · size + min_bound)`` (unclamped polar
coordinates, as the reference does).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from lidarseg_cli.backends.points import Voxelization, check_coords, pack_keys, unpack_keys

__all__ = [
    "CYLINDER3D_GRID",
    "POLARNET_GRID",
    "CylindricalGrid",
    "GridAssignment",
    "cartesian_to_polar",
    "grid_voxelize",
    "majority_vote",
    "polar_point_features",
]

Float3 = tuple[float, float, float]
Int3 = tuple[int, int, int]


def cartesian_to_polar(xyz: torch.Tensor) -> torch.Tensor:
    """``[N, >=3]`` Cartesian points → ``[N, 3]`` (ρ, φ, z) with φ = atan2(y, x) ∈ [−π, π]."""
    x, y, z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    return torch.stack([torch.hypot(x, y), torch.atan2(y, x), z], dim=1)


@dataclass(frozen=True)
class GridAssignment:
    """Where every point falls: ``polar [N, 3]``, integer ``cells [N, 3]`` and ``offsets [N, 3]``."""

    polar: torch.Tensor
    cells: torch.Tensor
    offsets: torch.Tensor


@dataclass(frozen=True)
class CylindricalGrid:
    """A (ρ, φ, z) grid of ``grid_size`` cells over ``[min_bound, max_bound]`` (metres, radians)."""

    grid_size: Int3
    min_bound: Float3
    max_bound: Float3

    def __post_init__(self) -> None:
        if len(self.grid_size) != 3 or any(int(g) < 2 for g in self.grid_size):
            raise ValueError(f"grid_size needs three sizes >= 2, got {self.grid_size}")
        if any(hi <= lo for lo, hi in zip(self.min_bound, self.max_bound, strict=True)):
            raise ValueError(f"max_bound {self.max_bound} must exceed min_bound {self.min_bound} everywhere")

    @property
    def cell_size(self) -> Float3:
        """``(max_bound − min_bound) / (grid_size − 1)`` per dimension (SPEC §2)."""
        a, b, c = (
            (hi - lo) / (g - 1) for lo, hi, g in zip(self.min_bound, self.max_bound, self.grid_size, strict=True)
        )
        return (a, b, c)

    def partition(self, xyz: torch.Tensor) -> GridAssignment:
        """Assign points ``[N, >=3]`` (Cartesian) to cells: clamp into range, then floor."""
        polar = cartesian_to_polar(xyz[:, :3].to(torch.float64))
        lo = polar.new_tensor(self.min_bound)
        hi = polar.new_tensor(self.max_bound)
        size = polar.new_tensor(self.cell_size)
        cells = torch.floor((torch.minimum(torch.maximum(polar, lo), hi) - lo) / size).to(torch.int64)
        cells = torch.minimum(cells, cells.new_tensor(self.grid_size) - 1)  # guard against rounding at hi
        centres = (cells.to(torch.float64) + 0.5) * size + lo
        dtype = xyz.dtype if xyz.is_floating_point() else torch.float32
        return GridAssignment(polar.to(dtype), cells, (polar - centres).to(dtype))

    def bev_index(self, cells: torch.Tensor, batch_index: torch.Tensor | None = None) -> torch.Tensor:
        """Flat index ``(b · R + ρ_i) · Φ + φ_i`` of each point's bird's-eye-view cell."""
        flat = cells[:, 0] * self.grid_size[1] + cells[:, 1]
        if batch_index is not None:
            flat = flat + batch_index.to(flat) * (self.grid_size[0] * self.grid_size[1])
        return flat


CYLINDER3D_GRID = CylindricalGrid((480, 360, 32), (0.0, -math.pi, -4.0), (50.0, math.pi, 2.0))
"""Cylinder3D's partition on SemanticKITTI: ρ ∈ [0, 50] m, φ ∈ [−π, π], z ∈ [−4, 2] m."""
POLARNET_GRID = CylindricalGrid((480, 360, 32), (3.0, -math.pi, -3.0), (50.0, math.pi, 1.5))
"""PolarNet's BEV grid (× 32 height bins): ρ ∈ [3, 50] m, φ ∈ [−π, π], z ∈ [−3, 1.5] m."""


def polar_point_features(points: torch.Tensor, assignment: GridAssignment) -> torch.Tensor:
    """The 9 per-point features ``[ρ, φ, z, x, y, intensity, Δρ, Δφ, Δz]`` (Δ = offset to the cell centre)."""
    intensity = points[:, 3:4] if points.shape[1] > 3 else points.new_zeros(points.shape[0], 1)
    return torch.cat([assignment.polar, points[:, :2], intensity, assignment.offsets], dim=1).to(torch.float32)


def grid_voxelize(
    cells: torch.Tensor, batch_index: torch.Tensor | None, cell_size: Float3 = (1.0, 1.0, 1.0)
) -> Voxelization:
    """Unique occupied cells of integer ``cells [N, 3]`` (absolute grid indices, not shifted).

    Returns a :class:`~lidarseg_cli.backends.points.Voxelization` whose ``coords`` are
    ``(batch, i, j, k)`` sorted by packed key, with the point→voxel ``inverse``, ``first`` point and
    ``counts``; ``grid_min`` is zero.
    """
    n = int(cells.shape[0])
    device = cells.device
    batch = (
        torch.zeros(n, dtype=torch.int64, device=device)
        if batch_index is None
        else batch_index.to(device=device, dtype=torch.int64)
    )
    coords = torch.cat([batch[:, None], cells.to(torch.int64)], dim=1)
    check_coords(coords)
    keys, inverse, counts = torch.unique(pack_keys(coords), sorted=True, return_inverse=True, return_counts=True)
    first = torch.full((keys.shape[0],), n, dtype=torch.int64, device=device)
    first.scatter_reduce_(0, inverse, torch.arange(n, device=device), reduce="amin", include_self=True)
    num_batches = int(batch.max()) + 1 if n else 1
    grid_min = torch.zeros(num_batches, 3, dtype=torch.int64, device=device)
    return Voxelization(unpack_keys(keys), inverse, first, counts, grid_min, cell_size)


def majority_vote(labels: torch.Tensor, inverse: torch.Tensor, num_voxels: int) -> torch.Tensor:
    """The most frequent label ``[V]`` among each voxel's points (ties → the smallest label id).

    Every label value counts, the ignore index included (as the reference does), so a voxel of
    mostly unlabelled points is itself ignored. Voxels without points get ``-1``.
    """
    labels = labels.to(torch.int64)
    inverse = inverse.to(torch.int64)
    if labels.numel() == 0:
        return torch.full((num_voxels,), -1, dtype=torch.int64, device=labels.device)
    lo = int(labels.min())
    span = int(labels.max()) - lo + 1
    pairs, counts = torch.unique(inverse * span + (labels - lo), return_counts=True)
    voxel = torch.div(pairs, span, rounding_mode="floor")
    value = pairs - voxel * span
    score = counts * span + (span - 1 - value)  # more points first, then the smaller label
    best = torch.full((num_voxels,), -1, dtype=torch.int64, device=labels.device)
    best.scatter_reduce_(0, voxel, score, reduce="amax", include_self=True)
    winner = score == best[voxel]
    out = torch.full((num_voxels,), -1, dtype=torch.int64, device=labels.device)
    out[voxel[winner]] = value[winner] + lo
    return out
