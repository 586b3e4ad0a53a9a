"""Kernel maps of the native backend: which input site feeds which output site through which offset.

Coordinates are packed into int64 keys (:func:`lidarseg_cli.backends.points.pack_keys`, linear in
every field). A submanifold map sorts the keys once (voxelized and downsampled coordinates are
already sorted, so usually not even that) and looks up only half of the non-centre offsets, because
the pairs of ``-d`` are the pairs of ``d`` with input and output swapped and the centre offset is the
identity: with a vectorised ``torch.searchsorted``, or on large CPU scans with numba installed a
merge join (:mod:`~lidarseg_cli.backends.native.maps_numba`).
A strided map derives the candidate output of every (input, offset) arithmetically and numbers
the outputs with one ``torch.unique``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import torch

from lidarseg_cli.backends.base import Triple
from lidarseg_cli.backends.grid import BIAS, RADIX
from lidarseg_cli.backends.native import maps_numba
from lidarseg_cli.backends.points import check_coords, offset_key, pack_keys, unpack_keys


@dataclass(frozen=True)
class KernelMap:
    """Pairs ``(in_idx[p], out_idx[p])`` grouped in segments ``(kernel index, start, count)``.

    Within one segment both index columns are unique (a kernel offset connects every site to at
    most one other), so scattering segment by segment is free of write conflicts. ``centre`` is a
    kernel index applied as the identity map (``out = in``) without any gather or scatter.
    """

    in_idx: torch.Tensor
    out_idx: torch.Tensor
    segments: tuple[tuple[int, int, int], ...]
    centre: int | None
    n_in: int
    n_out: int
    in_coords: torch.Tensor
    out_coords: torch.Tensor
    out_keys: torch.Tensor | None = None
    """Sorted packed keys of ``out_coords`` when known (strided maps), reused by later maps."""
    derived: dict[Any, Any] = field(default_factory=dict, init=False, repr=False, compare=False)
    """Layouts derived from this map once and reused by every conv on it (e.g. the padded layout)."""

    @property
    def num_pairs(self) -> int:
        """Neighbour pairs including the identity centre."""
        return int(self.in_idx.numel()) + (self.n_in if self.centre is not None else 0)

    def transposed(self) -> KernelMap:
        """The adjoint map: same offsets, input and output swapped."""
        return replace(
            self,
            in_idx=self.out_idx,
            out_idx=self.in_idx,
            n_in=self.n_out,
            n_out=self.n_in,
            in_coords=self.out_coords,
            out_coords=self.in_coords,
            out_keys=None,
        )


def kernel_index(d: tuple[int, int, int], kernel: Triple) -> int:
    """Canonical (C-order) index of the kernel position ``d`` (``0 <= d < k``)."""
    return (d[0] * kernel[1] + d[1]) * kernel[2] + d[2]


MapMethod = Literal["auto", "torch", "numba"]


def build_submanifold(
    coords: torch.Tensor,
    kernel: Triple,
    keys: torch.Tensor | None = None,
    assume_sorted: bool = False,
    method: MapMethod = "auto",
) -> KernelMap:
    """Map of a stride-1 convolution with an odd kernel centred on every active site.

    Only the offsets below the centre are looked up (the others are their mirror images, the
    centre is the identity). Large scans on CPU use the numba merge join of
    :mod:`~lidarseg_cli.backends.native.maps_numba` when numba is installed, everything else the
    torch search of :func:`_half_pairs_torch`; both give the same map. ``keys``/``assume_sorted``
    let callers pass the packed keys they already have (e.g. from ``torch.unique``); ``method``
    picks the builder (``auto``: numba where :func:`maps_numba.wanted` says so).
    """
    n = int(coords.shape[0])
    volume = math.prod(kernel)
    centre = volume // 2
    device = coords.device
    if keys is None:
        keys = pack_keys(coords)
    perm: torch.Tensor | None = None
    if not assume_sorted and n > 1 and not bool((keys[1:] > keys[:-1]).all()):
        keys, perm = torch.sort(keys)
    empty = torch.empty(0, dtype=torch.int64, device=device)
    if n == 0 or centre == 0:
        return KernelMap(empty, empty, (), centre, n, n, coords, coords)
    if method == "numba" or (method == "auto" and maps_numba.wanted(n, device)):
        src, dst, counts = maps_numba.half_pairs(keys, _row_deltas(kernel), kernel[2], centre)
    else:
        src, dst, counts = _half_pairs_torch(keys, kernel)
    half_pairs = int(src.numel())
    if perm is not None:
        src, dst = perm[src], perm[dst]
    in_idx = torch.cat([src, dst])  # first half: offset d (in = the neighbour); second: its mirror -d
    out_idx = torch.cat([dst, src])
    segments: list[tuple[int, int, int]] = []
    start = 0
    for h, count in enumerate(counts):
        if count:
            segments.append((h, start, count))
            segments.append((volume - 1 - h, half_pairs + start, count))
        start += count
    segments.sort(key=lambda s: s[1])
    return KernelMap(in_idx, out_idx, tuple(segments), centre, n, n, coords, coords)


def _row_deltas(kernel: Triple) -> list[int]:
    """Key offsets of the lowest last-axis position of every ``(d0, d1)`` kernel row up to the centre's."""
    r0, r1, r2 = (k // 2 for k in kernel)
    rows = [(a, b) for a in range(kernel[0]) for b in range(kernel[1])][: math.prod(kernel) // 2 // kernel[2] + 1]
    return [offset_key((a - r0, b - r1, -r2)) for a, b in rows]


def _half_pairs_torch(keys: torch.Tensor, kernel: Triple) -> tuple[torch.Tensor, torch.Tensor, list[int]]:
    """``(src, dst, counts)`` of the offsets below the centre by vectorised search in sorted ``keys``.

    Offsets sharing ``(d0, d1)`` are answered by one ``searchsorted`` for the lowest ``d2`` followed
    by a walk through the sorted keys (the neighbours along the last axis are adjacent there), so a
    3³ kernel needs 4 searches instead of 13: the centre's own row needs none, its lower neighbours
    sit at most ``r2`` places before each key. The walk runs for all rows at once.
    """
    n = int(keys.numel())
    device = keys.device
    centre = math.prod(kernel) // 2
    r2, k2 = kernel[2] // 2, kernel[2]
    deltas = torch.tensor(_row_deltas(kernel), dtype=torch.int64, device=device)
    n_rows = int(deltas.numel())  # rows holding kernel indices below the centre; the last one is the centre's
    low = keys[None, :] + deltas[:, None]  # [R, N], every row sorted
    first = torch.empty(n_rows, n, dtype=torch.int32, device=device)
    if n_rows > 1:
        torch.searchsorted(keys, low[:-1], out_int32=True, out=first[:-1])
    last = torch.arange(n, dtype=torch.int32, device=device)
    for back in range(1, r2 + 1):  # keys are unique: count the keys in [key - r2, key) before each key
        shift = min(back, n)
        before = torch.cat([keys.new_full((shift,), torch.iinfo(torch.int64).min), keys[: n - shift]])
        last -= (before >= low[-1]).to(torch.int32)
    first[-1] = last
    # a sentinel past the end replaces clamping the positions; it equals no key
    ext = torch.cat([keys, keys.new_full((1,), torch.iinfo(torch.int64).max)])
    mask = torch.empty(n_rows, k2, n, dtype=torch.bool, device=device)
    pos = torch.empty(n_rows, k2, n, dtype=torch.int32, device=device)
    p = first
    for t in range(k2):  # candidate t of row r sits at p + (#hits before t)
        pos[:, t] = p
        torch.eq(ext[p], low + t if t else low, out=mask[:, t])
        if t + 1 < k2:
            p = p + mask[:, t]
    flat_mask = mask.view(n_rows * k2, n)[:centre]  # row = kernel index
    counts = flat_mask.sum(1).tolist()
    flat = flat_mask.reshape(-1).nonzero().squeeze(1)  # one pass: row-major, so grouped by kernel index
    dst = torch.remainder(flat, n)
    src = pos.view(n_rows * k2, n)[:centre].reshape(-1)[flat].to(torch.int64)
    return src, dst, counts


def build_strided(coords: torch.Tensor, kernel: Triple, stride: Triple, padding: Triple) -> KernelMap:
    """Map of a strided convolution: input ``c`` feeds output ``o`` through ``d`` iff ``c = o*s - p + d``.

    Output coordinates are every ``o`` reached by an active input (unbounded grid), sorted by key.
    """
    n = int(coords.shape[0])
    device = coords.device
    c = coords.to(torch.int64)
    key = (c[:, 0] * RADIX**3)[None, None, None, :]
    valid: torch.Tensor | None = None
    shapes = ((-1, 1, 1, 1), (1, -1, 1, 1), (1, 1, -1, 1))
    for axis in range(3):
        d = torch.arange(kernel[axis], device=device, dtype=torch.int64)
        t = c[:, axis + 1][None, :] + padding[axis] - d[:, None]  # [k_a, N]
        ok = torch.remainder(t, stride[axis]) == 0
        o = torch.div(t, stride[axis], rounding_mode="floor")
        part = (o + BIAS) * RADIX ** (2 - axis)
        key = key + part.view(*shapes[axis][:3], n)
        ok = ok.view(*shapes[axis][:3], n)
        valid = ok if valid is None else valid & ok
    assert valid is not None
    volume = math.prod(kernel)
    key = key.reshape(volume, n)
    valid = valid.reshape(volume, n)
    counts = valid.sum(dim=1).tolist()
    cand = key[valid]
    in_idx = torch.arange(n, device=device).expand(volume, n)[valid]
    out_keys, out_idx = torch.unique(cand, sorted=True, return_inverse=True)
    out_coords = unpack_keys(out_keys)
    check_coords(out_coords)
    segments: list[tuple[int, int, int]] = []
    start = 0
    for k, count in enumerate(counts):
        if count:
            segments.append((k, start, count))
        start += count
    return KernelMap(in_idx, out_idx, tuple(segments), None, n, int(out_keys.numel()), coords, out_coords, out_keys)
