"""The numba merge-join kernel maps equal the torch ones exactly, and convolutions on them match dense float64."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from backends.dense_reference import dense_subm
from helpers import kitti_scan

from lidarseg_cli.backends.native import NativeBackend, build_submanifold, maps_numba
from lidarseg_cli.backends.points import pack_keys

pytest.importorskip("numba")

KERNELS = [(3, 3, 3), (5, 5, 5), (1, 3, 3), (3, 1, 5), (3, 3, 1), (1, 1, 3), (1, 1, 1), (5, 3, 1)]


def real_coords(voxel_size: float) -> torch.Tensor:
    """Voxel coordinates ``(0, i, j, k)`` of the real scan 00/000000 at ``voxel_size`` (sorted, unique)."""
    points = np.fromfile(kitti_scan(0), dtype=np.float32).reshape(-1, 4)[:, :3]
    v = torch.floor(torch.from_numpy(points) / voxel_size).long()
    v = torch.cat([torch.zeros(len(v), 1, dtype=torch.long), v - v.min(0).values], 1)
    return torch.unique(v, dim=0).to(torch.int32)


def assert_same_map(a, b) -> None:
    assert torch.equal(a.in_idx, b.in_idx) and torch.equal(a.out_idx, b.out_idx)
    assert a.segments == b.segments and a.centre == b.centre and (a.n_in, a.n_out) == (b.n_in, b.n_out)


@pytest.mark.parametrize(("voxel_size", "kernel"), [(0.3, k) for k in KERNELS] + [(0.05, (3, 3, 3)), (0.05, (3, 1, 5))])
def test_numba_map_equals_torch_map_on_a_real_scan(voxel_size: float, kernel) -> None:
    coords = real_coords(voxel_size)
    g = torch.Generator().manual_seed(0)
    for c in (coords, coords[torch.randperm(len(coords), generator=g)]):  # sorted, then shuffled
        torch_map = build_submanifold(c, kernel, method="torch")
        numba_map = build_submanifold(c, kernel, method="numba")
        assert_same_map(torch_map, numba_map)
        assert torch_map.in_idx.numel() > 0 or kernel == (1, 1, 1)


def test_numba_map_with_known_keys_and_two_scans() -> None:
    coords = real_coords(0.3)
    two = torch.cat([coords, coords.clone().index_fill_(1, torch.tensor([0]), 1)])  # batch 0 and 1
    keys = pack_keys(two)
    assert_same_map(
        build_submanifold(two, (3, 3, 3), keys=keys, assume_sorted=True, method="torch"),
        build_submanifold(two, (3, 3, 3), keys=keys, assume_sorted=True, method="numba"),
    )
    m = build_submanifold(two, (3, 3, 3), method="numba")
    half = len(coords)
    crosses = (m.in_idx < half) != (m.out_idx < half)
    assert not bool(crosses.any()), "no pair may connect two scans of a batch"


def test_auto_uses_numba_for_large_cpu_scans_only(monkeypatch: pytest.MonkeyPatch) -> None:
    cpu = torch.device("cpu")
    assert maps_numba.wanted(maps_numba.MIN_SITES, cpu)
    assert not maps_numba.wanted(maps_numba.MIN_SITES - 1, cpu)
    assert not maps_numba.wanted(10**6, torch.device("meta"))
    monkeypatch.setenv(maps_numba.ENV, "torch")
    assert not maps_numba.wanted(10**6, cpu)


@pytest.mark.parametrize("kernel", [(3, 3, 3), (1, 3, 3), (5, 3, 1)])
def test_convolution_on_numba_maps_matches_dense_float64(monkeypatch: pytest.MonkeyPatch, kernel) -> None:
    """Forward and both gradients of a submanifold conv whose map the backend built with numba."""
    monkeypatch.setattr(maps_numba, "MIN_SITES", 0)  # small input, numba path
    g = torch.Generator().manual_seed(4)
    raw = torch.cat([torch.randint(0, 2, (400, 1), generator=g), torch.randint(0, 8, (400, 3), generator=g)], 1)
    coords = torch.unique(raw, dim=0).to(torch.int32)
    coords = coords[torch.randperm(len(coords), generator=g)]
    feats = torch.randn(len(coords), 3, generator=g, dtype=torch.float64)
    weight = torch.randn(int(np.prod(kernel)), 3, 4, generator=g, dtype=torch.float64)
    be = NativeBackend()
    fs, ws = feats.clone().requires_grad_(), weight.clone().requires_grad_()
    fd, wd = feats.clone().requires_grad_(), weight.clone().requires_grad_()
    y = be.conv3d(be.sparse_tensor(coords, fs), ws, None, kernel_size=kernel, stride=1, padding=0, transposed=False)
    ref = dense_subm(coords, fd, wd, kernel)
    torch.testing.assert_close(y.feats, ref, rtol=1e-10, atol=1e-10)
    up = torch.randn(ref.shape, generator=g, dtype=torch.float64)
    for a, b in zip(torch.autograd.grad(y.feats, (fs, ws), up), torch.autograd.grad(ref, (fd, wd), up), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)


def test_no_writable_numba_cache_compiles_per_process(monkeypatch: pytest.MonkeyPatch) -> None:
    """A read-only install (numba finds no cache location) still gets the numba maps, uncached."""
    import numba

    real_njit = numba.njit
    calls: list[bool] = []

    def njit(*args, **kwargs):
        calls.append(bool(kwargs.get("cache")))
        if kwargs.get("cache"):
            raise RuntimeError("cannot cache function 'merge_pairs': no locator available for file")
        return real_njit(*args, **kwargs)

    monkeypatch.setattr(numba, "njit", njit)
    maps_numba._kernel.cache_clear()
    try:
        coords = real_coords(0.3)
        assert_same_map(
            build_submanifold(coords, (3, 3, 3), method="torch"), build_submanifold(coords, (3, 3, 3), method="numba")
        )
        assert calls == [True, False]
    finally:
        maps_numba._kernel.cache_clear()  # the next user compiles (or loads) the cached kernel again
