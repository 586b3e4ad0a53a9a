"""The compiled scatter-add equals ``index_add_`` bit for bit, and convolutions on it match dense float64."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from backends.dense_reference import dense_strided, dense_subm, dense_transposed
from helpers import kitti_scan

from lidarseg_cli.backends.native import NativeBackend, scatter_numba

pytest.importorskip("numba")


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("cols", [1, 3, 15, 16, 17, 32, 48, 64, 96, 128])
@pytest.mark.parametrize("threads", [1, 2])
def test_equals_index_add_bit_for_bit(dtype: torch.dtype, cols: int, threads: int) -> None:
    """Repeated rows, every column split (whole cache lines per thread), the same order of additions."""
    g = torch.Generator().manual_seed(cols)
    rows, pairs = 257, 20_000
    base = torch.randn(rows, cols, generator=g).to(dtype)
    src = (torch.randn(pairs, cols, generator=g) * 10 ** torch.randint(-3, 4, (pairs, 1), generator=g)).to(dtype)
    index = torch.randint(0, rows, (pairs,), generator=g)
    expect = base.clone().index_add_(0, index, src)
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        got = base.clone()
        scatter_numba.index_add_rows(got, index, src)
    finally:
        torch.set_num_threads(previous)
    assert torch.equal(got, expect)


def test_non_finite_values_and_a_strided_output_follow_index_add() -> None:
    src = torch.tensor([[1.0, float("inf")], [float("nan"), 2.0], [3.0, -float("inf")]])
    index = torch.tensor([0, 1, 0])
    wide = torch.zeros(2, 4)
    out = wide[:, ::2]  # not contiguous: written back in place
    scatter_numba.index_add_rows(out, index, src)
    expect = torch.zeros(2, 2).index_add_(0, index, src)
    torch.testing.assert_close(out, expect, equal_nan=True)
    assert torch.equal(wide[:, 1::2], torch.zeros(2, 2))


def test_auto_uses_the_compiled_scatter_for_large_narrow_cpu_scatters(monkeypatch: pytest.MonkeyPatch) -> None:
    n = scatter_numba.MIN_PAIRS
    out, src = torch.zeros(10, 32), torch.zeros(n, 32)
    assert scatter_numba.wanted(out, src)
    assert scatter_numba.wanted(out.bfloat16(), src.bfloat16())
    assert not scatter_numba.wanted(out, src[: n - 1])
    assert not scatter_numba.wanted(
        torch.zeros(10, scatter_numba.MAX_COLS + 1), torch.zeros(n, scatter_numba.MAX_COLS + 1)
    )
    assert not scatter_numba.wanted(out.double(), src.double())  # float64 (the references) stays on index_add_
    assert not scatter_numba.wanted(out, src.bfloat16())
    assert not scatter_numba.wanted(out.to("meta"), src.to("meta"))
    monkeypatch.setenv(scatter_numba.ENV, "torch")
    assert not scatter_numba.wanted(out, src)


def _real_sites(voxel_size: float) -> torch.Tensor:
    points = np.fromfile(kitti_scan(0), dtype=np.float32).reshape(-1, 4)[:, :3]
    v = torch.floor(torch.from_numpy(points) / voxel_size).long()
    v = torch.cat([torch.zeros(len(v), 1, dtype=torch.long), v - v.min(0).values], 1)
    return torch.unique(v, dim=0).to(torch.int32)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_a_real_scan_s_convolutions_are_the_same_with_either_scatter(monkeypatch: pytest.MonkeyPatch, dtype) -> None:
    """Submanifold, strided and transposed convs on the real scan: forward and gradients bit for bit."""
    coords = _real_sites(0.2)
    g = torch.Generator().manual_seed(1)
    feats = torch.randn(len(coords), 16, generator=g).to(dtype)
    weights = {k: (torch.randn(27, 16, 16, generator=g) * 0.1).to(dtype) for k in ("subm", "down", "up")}

    def run(mode: str) -> list[torch.Tensor]:
        monkeypatch.setenv(scatter_numba.ENV, mode)
        be = NativeBackend()
        f = feats.clone().requires_grad_()
        ws = {k: w.clone().requires_grad_() for k, w in weights.items()}
        x = be.sparse_tensor(coords, f)
        y = be.conv3d(x, ws["subm"], None, kernel_size=(3, 3, 3), stride=(1, 1, 1), padding=(0, 0, 0), transposed=False)
        d = be.conv3d(y, ws["down"], None, kernel_size=(3, 3, 3), stride=(2, 2, 2), padding=(1, 1, 1), transposed=False)
        u = be.conv3d(d, ws["up"], None, kernel_size=(3, 3, 3), stride=(2, 2, 2), padding=(1, 1, 1), transposed=True)
        out = u.feats + y.feats
        up = torch.randn(out.shape, generator=torch.Generator().manual_seed(2)).to(dtype)
        return [out.detach(), *torch.autograd.grad(out, (f, *ws.values()), up)]

    assert len(coords) > scatter_numba.MIN_PAIRS  # the compiled path really runs on these scatters
    for a, b in zip(run("torch"), run("auto"), strict=True):
        assert torch.equal(a, b)


@pytest.mark.parametrize("kind", ["subm", "strided"])
def test_convolutions_on_the_compiled_scatter_match_dense_float64(monkeypatch: pytest.MonkeyPatch, kind: str) -> None:
    """float32 convs with every scatter compiled (no size threshold) against the dense float64 reference."""
    monkeypatch.setattr(scatter_numba, "MIN_PAIRS", 0)
    g = torch.Generator().manual_seed(3)
    raw = torch.cat([torch.randint(0, 2, (500, 1), generator=g), torch.randint(0, 10, (500, 3), generator=g)], 1)
    coords = torch.unique(raw, dim=0).to(torch.int32)
    coords = coords[torch.randperm(len(coords), generator=g)]
    feats = torch.randn(len(coords), 5, generator=g, dtype=torch.float64)
    weight = torch.randn(27, 5, 6, generator=g, dtype=torch.float64)
    be = NativeBackend()
    fs, ws = feats.float().requires_grad_(), weight.float().requires_grad_()
    fd, wd = feats.clone().requires_grad_(), weight.clone().requires_grad_()
    stride, padding = ((1, 1, 1), (0, 0, 0)) if kind == "subm" else ((2, 2, 2), (1, 1, 1))
    y = be.conv3d(be.sparse_tensor(coords, fs), ws, None, kernel_size=(3, 3, 3), stride=stride, padding=padding,
                  transposed=False)  # fmt: skip
    if kind == "subm":
        ref = dense_subm(coords, fd, wd, (3, 3, 3))
    else:
        ref = dense_strided(coords, fd, wd, (3, 3, 3), stride, padding, y.coords)
    torch.testing.assert_close(y.feats.double(), ref, rtol=1e-5, atol=1e-5)
    up = torch.randn(ref.shape, generator=g, dtype=torch.float64)
    got = torch.autograd.grad(y.feats, (fs, ws), up.float())
    for a, b in zip(got, torch.autograd.grad(ref, (fd, wd), up), strict=True):
        torch.testing.assert_close(a.double(), b, rtol=1e-5, atol=1e-4)
    if kind == "strided":  # and back up: the transposed conv's scatter
        wt = torch.randn(27, 6, 2, generator=g, dtype=torch.float64)
        ys, yd = y.feats.detach().double().float().requires_grad_(), y.feats.detach().double().requires_grad_()
        wts, wtd = wt.float().requires_grad_(), wt.clone().requires_grad_()
        kw = {"kernel_size": (3, 3, 3), "stride": stride, "padding": padding, "transposed": True}
        u = be.conv3d(y.replace(ys), wts, None, **kw)
        ref_up = dense_transposed(y.coords, yd, wtd, (3, 3, 3), stride, padding, coords)
        torch.testing.assert_close(u.feats.double(), ref_up, rtol=1e-5, atol=1e-4)
        up2 = torch.randn(ref_up.shape, generator=g, dtype=torch.float64)
        for a, b in zip(
            torch.autograd.grad(u.feats, (ys, wts), up2.float()),
            torch.autograd.grad(ref_up, (yd, wtd), up2),
            strict=True,
        ):
            torch.testing.assert_close(a.double(), b, rtol=1e-5, atol=1e-4)
