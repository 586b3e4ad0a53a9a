"""Memory-bounded inference for huge scans (aggregated sweeps): voxel-level argmax, chunks, tiles.

Which measure applies is what the model declares in its segmentor capabilities
(:class:`lidarseg_cli.models.api.Capabilities`), built-in or plugin alike; each gives the
predictions of the one-pass path (:func:`forward_logits` + argmax):

* **Voxel-level argmax** (a :class:`~lidarseg_cli.models.api.TilingSpec` with ``per_voxel``, e.g.
  MinkUNet): every point of a voxel gets that voxel's logits, so the argmax is taken over the
  ``[V, C]`` voxel logits and only the int64 voxel prediction is gathered to the points; no
  ``[N, C]`` point-logit tensor exists.
* **Point chunks** (``eval.max_points``, a :class:`~lidarseg_cli.models.api.PointChunks`, e.g.
  Cylinder3D): the model runs its per-point layers ``max_points`` points at a time.
* **Tiles** (``eval.max_voxels``, a ``TilingSpec``, e.g. MinkUNet and SPVCNN): a scan with more
  voxels is cut into x-y tiles; each tile's network pass sees the tile's voxels plus an overlap of
  the network's receptive field (:func:`receptive_field`) in the scan's own voxel grid, and keeps
  the predictions of its core only, so every kept prediction saw exactly the inputs it sees in one
  pass. The peak memory of the network is then that of ``max_voxels`` voxels instead of the whole
  scan's. A smaller ``eval.tile_overlap`` (metres) allows smaller tiles, approximately (near tile
  borders).

Scans of a batch are processed one at a time on this path (the models never mix scans).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from lidarseg_cli.backends.points import Voxelization
from lidarseg_cli.data.batch import PointBatch
from lidarseg_cli.errors import ConfigError
from lidarseg_cli.models.api import TilingSpec, capabilities_of

__all__ = [
    "TILE_CELL",
    "Tile",
    "chunked_predict",
    "halo_cells",
    "minkunet_tiles",
    "plan_tiles",
    "receptive_field",
    "spvcnn_tiles",
    "supports_chunking",
    "tiled_logits",
]

TILE_CELL = 16
"""Tile granularity in stride-1 voxels: the coarsest stride of the MinkUNet/SPVCNN encoders."""


def supports_chunking(model: nn.Module) -> bool:
    """Whether :func:`chunked_predict` applies: the model declares tiling or point chunks."""
    caps = capabilities_of(model)
    return caps.tiling is not None or caps.point_chunks is not None


def receptive_field(model: nn.Module) -> int | None:
    """The declared receptive-field radius in stride-1 voxels (``None``: the model does not tile)."""
    tiling = capabilities_of(model).tiling
    return None if tiling is None else tiling.receptive_field


def _tiling(model: nn.Module) -> TilingSpec:
    return capabilities_of(model).require_tiling(type(model).__name__)


@dataclass(frozen=True)
class Tile:
    """A tile in cell units (``[a0, a1) × [b0, b1)`` of :data:`TILE_CELL`-voxel columns).

    ``core`` is the part whose predictions are kept, ``window`` the core plus the overlap (what the
    network sees), ``voxels`` the number of voxels in the window.
    """

    core: tuple[int, int, int, int]
    window: tuple[int, int, int, int]
    voxels: int


def plan_tiles(cells: np.ndarray, max_voxels: int, halo: int) -> list[Tile]:
    """Tiles covering every voxel once with at most ``max_voxels`` voxels per window.

    ``cells`` ``[V, 2]`` are the voxels' non-negative x-y cell indices, ``halo`` the overlap in
    cells. Guillotine cuts, greedy: a box whose window is too full gives away the largest slab
    (along its longer side, else the other) whose window fits, and the rest is cut again; when no
    slab fits, the box is halved at the median of its voxels. Raises :class:`ConfigError` when
    even a one-cell core's window exceeds ``max_voxels``.
    """
    if cells.shape[0] == 0:
        return []
    shape = (int(cells[:, 0].max()) + 1, int(cells[:, 1].max()) + 1)
    hist = np.zeros(shape, dtype=np.int64)
    np.add.at(hist, (cells[:, 0], cells[:, 1]), 1)
    table = np.zeros((shape[0] + 1, shape[1] + 1), dtype=np.int64)
    table[1:, 1:] = hist.cumsum(0).cumsum(1)

    def window(box: tuple[int, int, int, int]) -> tuple[int, int, int, int]:
        a0, a1, b0, b1 = box
        return (max(a0 - halo, 0), min(a1 + halo, shape[0]), max(b0 - halo, 0), min(b1 + halo, shape[1]))

    def count(box: tuple[int, int, int, int]) -> int:
        a0, a1, b0, b1 = window(box)
        return int(table[a1, b1] - table[a0, b1] - table[a1, b0] + table[a0, b0])

    def shrink(box: tuple[int, int, int, int]) -> tuple[int, int, int, int] | None:
        a0, a1, b0, b1 = box
        occupied = np.nonzero(hist[a0:a1, b0:b1])
        if occupied[0].size == 0:
            return None
        return (
            a0 + int(occupied[0].min()),
            a0 + int(occupied[0].max()) + 1,
            b0 + int(occupied[1].min()),
            b0 + int(occupied[1].max()) + 1,
        )

    def slab(box: tuple[int, int, int, int], axis: int, k: int) -> tuple[int, int, int, int]:
        a0, a1, b0, b1 = box
        return (a0, a0 + k, b0, b1) if axis == 0 else (a0, a1, b0, b0 + k)

    def rest(box: tuple[int, int, int, int], axis: int, k: int) -> tuple[int, int, int, int]:
        a0, a1, b0, b1 = box
        return (a0 + k, a1, b0, b1) if axis == 0 else (a0, a1, b0 + k, b1)

    def largest_slab(box: tuple[int, int, int, int], axis: int) -> int:
        """The widest slab at the start of ``box`` along ``axis`` whose window fits (0: none)."""
        lo, hi = 0, (box[1] - box[0] if axis == 0 else box[3] - box[2]) - 1
        while lo < hi:
            mid = (lo + hi + 1) // 2
            lo, hi = (mid, hi) if count(slab(box, axis, mid)) <= max_voxels else (lo, mid - 1)
        return lo

    tiles: list[Tile] = []
    pending = [(0, shape[0], 0, shape[1])]
    while pending:
        box = shrink(pending.pop())
        if box is None:
            continue
        n = count(box)
        if n <= max_voxels:
            tiles.append(Tile(box, window(box), n))
            continue
        sizes = (box[1] - box[0], box[3] - box[2])
        if sizes == (1, 1):
            raise ConfigError(
                f"eval.max_voxels = {max_voxels} cannot be met: the smallest inference tile with its "
                f"overlap holds {n} voxels",
                hint="raise eval.max_voxels, or lower eval.tile_overlap (then predictions near tile "
                "borders may differ from one pass)",
            )
        axes = (0, 1) if sizes[0] >= sizes[1] else (1, 0)
        for axis in axes:
            k = largest_slab(box, axis)
            if k:
                pending += [rest(box, axis, k), slab(box, axis, k)]  # the slab fits: next pop
                break
        else:
            axis = axes[0]
            profile = hist[box[0] : box[1], box[2] : box[3]].sum(axis=1 - axis)
            cumulative = np.cumsum(profile)
            cut = min(max(int(np.searchsorted(cumulative, cumulative[-1] / 2)) + 1, 1), profile.size - 1)
            pending += [rest(box, axis, cut), slab(box, axis, cut)]
    return tiles


def _inside(cells: torch.Tensor, box: tuple[int, int, int, int]) -> torch.Tensor:
    a0, a1, b0, b1 = box
    return (cells[:, 0] >= a0) & (cells[:, 0] < a1) & (cells[:, 1] >= b0) & (cells[:, 1] < b1)


def halo_cells(model: nn.Module, overlap_m: float | None) -> int:
    """The tiles' overlap in cells: ``overlap_m`` metres, or the receptive field when ``None``."""
    tiling = _tiling(model)
    radius = tiling.receptive_field if overlap_m is None else math.ceil(overlap_m / tiling.voxel_size)
    return math.ceil(radius / TILE_CELL)


def _cells(voxels: Voxelization) -> torch.Tensor:
    """The x-y tile cell ``[V, 2]`` of every voxel."""
    return torch.div(voxels.coords[:, 1:3].long(), TILE_CELL, rounding_mode="floor")


def tiled_logits(
    model: nn.Module, voxels: Voxelization, points: torch.Tensor, max_voxels: int, overlap_m: float | None = None
) -> Iterator[tuple[torch.Tensor, torch.Tensor]]:
    """``(ids, their logits)`` of each tile's core: passes of at most ``max_voxels`` voxels of one scan.

    ``voxels`` is the scan's grid (``tiling.voxelize``), ``points`` its points. A pass gets every point
    of its window's voxels; the ids are voxel ids when the model's tiling is ``per_voxel``, else point
    ids. A model that declares no tiling is a :class:`ConfigError`.
    """
    tiling = _tiling(model)
    cells = _cells(voxels)
    for tile in plan_tiles(cells.cpu().numpy(), max_voxels, halo_cells(model, overlap_m)):
        in_window = _inside(cells, tile.window)
        members = torch.nonzero(in_window[voxels.inverse]).squeeze(1)
        seen = torch.nonzero(in_window).squeeze(1)
        window = dataclasses.replace(
            voxels,
            coords=voxels.coords[seen],
            inverse=(torch.cumsum(in_window, 0) - 1)[voxels.inverse[members]],
            first=torch.searchsorted(members, voxels.first[seen]),
            counts=voxels.counts[seen],
        )
        logits = tiling.window_logits(points[members], window)
        if tiling.per_voxel:
            keep = _inside(cells[seen], tile.core)
            yield seen[keep], logits[keep]
        else:
            keep = _inside(cells, tile.core)[voxels.inverse[members]]
            yield members[keep], logits[keep]


minkunet_tiles = tiled_logits
"""The per-voxel case of :func:`tiled_logits` (the name callers of the first tiled family use)."""
spvcnn_tiles = tiled_logits
"""The per-point case of :func:`tiled_logits` (the name callers of the point-voxel family use)."""


def _tiled_predict(
    tiling: TilingSpec, model: nn.Module, scan: PointBatch, max_voxels: int | None, overlap_m: float | None
) -> torch.Tensor:
    """Point predictions ``[N]`` of one scan through its tiling spec: one pass, or tiles when over the cap."""
    voxels = tiling.voxelize(scan)
    if max_voxels is None or voxels.num_voxels <= max_voxels:
        pred = tiling.window_logits(scan.points, voxels).argmax(dim=1)
    else:
        size = voxels.num_voxels if tiling.per_voxel else scan.points.shape[0]
        pred = torch.full((size,), -1, dtype=torch.int64, device=scan.points.device)
        for index, logits in tiled_logits(model, voxels, scan.points, max_voxels, overlap_m):
            pred[index] = logits.argmax(dim=1)
    return pred[voxels.inverse] if tiling.per_voxel else pred


def chunked_predict(
    model: nn.Module,
    batch: PointBatch,
    *,
    max_points: int | None,
    max_voxels: int | None,
    tile_overlap: float | None = None,
) -> torch.Tensor:
    """Train-id predictions ``[N]`` (int64, on the batch's device) of a model that declares tiling or point chunks.

    Call in eval mode under ``torch.inference_mode()`` (and autocast if wanted), with ``batch`` on
    the model's device. ``max_voxels`` tiles the scans of a model with a tiling spec (which wins over
    point chunks when a scan is over the cap); ``max_points`` bounds a point-chunk model;
    ``tile_overlap`` (metres) replaces the receptive field as the tiles' overlap.
    """
    caps = capabilities_of(model)
    if caps.tiling is None and caps.point_chunks is None:
        raise ConfigError(f"{type(model).__name__} declares neither tiled nor point-chunked inference")
    out = torch.empty(batch.points.shape[0], dtype=torch.int64, device=batch.points.device)
    for b in range(batch.batch_size):
        part = batch.scan(b)
        scan = PointBatch(batch.points[part], batch.points.new_tensor([0, part.stop - part.start], dtype=torch.int64))
        if caps.point_chunks is not None and (caps.tiling is None or max_voxels is None):
            out[part] = caps.point_chunks.predict(scan, max_points)
        else:
            assert caps.tiling is not None
            out[part] = _tiled_predict(caps.tiling, model, scan, max_voxels, tile_overlap)
    return out
