"""Native sparse convolutions against dense float64 ``torch.nn.functional`` references."""

from __future__ import annotations

import math

import pytest
import torch
from backends.dense_reference import dense_strided, dense_subm, dense_transposed

from lidarseg_cli.backends.native import NativeBackend

torch.set_num_threads(2)


def random_sites(n: int, extent: int, batches: int = 2, seed: int = 0) -> torch.Tensor:
    """Unique random coordinates ``(b, i, j, k)`` in ``[0, extent)³``, int32."""
    g = torch.Generator().manual_seed(seed)
    raw = torch.cat(
        [torch.randint(0, batches, (n, 1), generator=g), torch.randint(0, extent, (n, 3), generator=g)], dim=1
    )
    unique = torch.unique(raw, dim=0).to(torch.int32)
    return unique[torch.randperm(unique.shape[0], generator=g)]  # unsorted: exercises the permutation


def make_input(n: int = 300, extent: int = 9, cin: int = 3, seed: int = 0, dtype=torch.float64):
    be = NativeBackend()
    coords = random_sites(n, extent, seed=seed)
    g = torch.Generator().manual_seed(seed + 1)
    feats = torch.randn(coords.shape[0], cin, generator=g, dtype=dtype)
    return be, coords, feats


def rand_weight(kernel, cin: int, cout: int, seed: int = 2, dtype=torch.float64) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(math.prod(kernel), cin, cout, generator=g, dtype=dtype)


def check_grads(sparse_out, dense_out, feats_s, w_s, feats_d, w_d, tol=1e-10):
    g = torch.Generator().manual_seed(7)
    upstream = torch.randn(dense_out.shape, generator=g, dtype=dense_out.dtype)
    torch.testing.assert_close(sparse_out, dense_out, rtol=tol, atol=tol)
    gs = torch.autograd.grad(sparse_out, (feats_s, w_s), upstream)
    gd = torch.autograd.grad(dense_out, (feats_d, w_d), upstream)
    torch.testing.assert_close(gs[0], gd[0], rtol=tol, atol=tol)
    torch.testing.assert_close(gs[1], gd[1], rtol=tol, atol=tol)


SUBM_KERNELS = [(3, 3, 3), (1, 3, 3), (3, 1, 3), (3, 1, 1), (1, 3, 1), (1, 1, 3), (1, 1, 1), (5, 3, 1)]


@pytest.mark.parametrize("kernel", SUBM_KERNELS)
def test_submanifold_matches_dense(kernel):
    be, coords, feats = make_input(cin=3)
    w = rand_weight(kernel, 3, 4)
    fs, ws = feats.clone().requires_grad_(), w.clone().requires_grad_()
    fd, wd = feats.clone().requires_grad_(), w.clone().requires_grad_()
    x = be.sparse_tensor(coords, fs)
    y = be.conv3d(x, ws, None, kernel_size=kernel, stride=(1, 1, 1), padding=(0, 0, 0), transposed=False)
    assert torch.equal(y.coords, coords) and y.stride == (1, 1, 1)
    check_grads(y.feats, dense_subm(coords, fd, wd, kernel), fs, ws, fd, wd)


STRIDED = [
    ((2, 2, 2), (2, 2, 2), (0, 0, 0)),
    ((3, 3, 3), (2, 2, 2), (1, 1, 1)),
    ((3, 3, 3), (2, 2, 1), (1, 1, 1)),
    ((2, 2, 1), (2, 2, 1), (0, 0, 0)),
    ((1, 3, 3), (1, 2, 2), (0, 1, 1)),
    ((3, 1, 3), (2, 1, 2), (1, 0, 1)),
    ((3, 3, 3), (3, 3, 3), (0, 0, 0)),
]


@pytest.mark.parametrize(("kernel", "stride", "padding"), STRIDED)
def test_strided_and_transposed_match_dense(kernel, stride, padding):
    be, coords, feats = make_input(cin=3, extent=11, seed=3)
    w = rand_weight(kernel, 3, 5)
    fs, ws = feats.clone().requires_grad_(), w.clone().requires_grad_()
    fd, wd = feats.clone().requires_grad_(), w.clone().requires_grad_()
    x = be.sparse_tensor(coords, fs)
    y = be.conv3d(x, ws, None, kernel_size=kernel, stride=stride, padding=padding, transposed=False)
    assert y.stride == stride
    # every output reached, nothing else: the set of o with c = o*s - p + d for some active c, d
    expect = set()
    for b, *c in coords.tolist():
        for d in torch.cartesian_prod(*(torch.arange(k) for k in kernel)).view(-1, 3).tolist():
            t = [c[a] + padding[a] - d[a] for a in range(3)]
            if all(t[a] % stride[a] == 0 for a in range(3)):
                expect.add((b, *(t[a] // stride[a] for a in range(3))))
    assert {tuple(r) for r in y.coords.tolist()} == expect
    dense = dense_strided(coords, fd, wd, kernel, stride, padding, y.coords)
    check_grads(y.feats, dense, fs, ws, fd, wd)

    # transposed conv back to the finer level: the adjoint, coordinates restored from the cache
    wt = rand_weight(kernel, 5, 2, seed=4)
    ys = y.feats.detach().clone().requires_grad_()
    yd = y.feats.detach().clone().requires_grad_()
    wts, wtd = wt.clone().requires_grad_(), wt.clone().requires_grad_()
    up = be.conv3d(y.replace(ys), wts, None, kernel_size=kernel, stride=stride, padding=padding, transposed=True)
    assert up.stride == (1, 1, 1) and torch.equal(up.coords, coords)
    dense_up = dense_transposed(y.coords, yd, wtd, kernel, stride, padding, coords)
    check_grads(up.feats, dense_up, ys, wts, yd, wtd)


def test_unet_chain_restores_every_level_and_reuses_maps():
    be, coords, feats = make_input(n=500, cin=2, extent=16, seed=5)
    x = be.sparse_tensor(coords, feats)
    kw = {"padding": (0, 0, 0), "transposed": False}
    w_s = rand_weight((3, 3, 3), 2, 2)
    w_d = rand_weight((2, 2, 2), 2, 2)
    levels = [x]
    for _ in range(3):
        t = be.conv3d(levels[-1], w_s, None, kernel_size=(3, 3, 3), stride=(1, 1, 1), **kw)
        t = be.conv3d(t, w_s, None, kernel_size=(3, 3, 3), stride=(1, 1, 1), **kw)
        levels.append(be.conv3d(t, w_d, None, kernel_size=(2, 2, 2), stride=(2, 2, 2), **kw))
    assert levels[-1].stride == (8, 8, 8)
    built = be.stats["maps_built"]
    assert built == 6  # one submanifold and one strided map per level, reused by the second conv
    t = levels[-1]
    for fine in reversed(levels[:-1]):
        t = be.conv3d(t, w_d, None, kernel_size=(2, 2, 2), stride=(2, 2, 2), padding=(0, 0, 0), transposed=True)
        assert t.stride == fine.stride and torch.equal(t.coords, fine.coords)
    assert be.stats["maps_built"] == built  # transposed convs reuse the encoder maps
    assert set(x.cache.coords) == {(1, 1, 1), (2, 2, 2), (4, 4, 4), (8, 8, 8)}


@pytest.mark.parametrize(
    ("kernel", "stride", "padding", "transposed"),
    [
        ((3, 3, 3), (1, 1, 1), (0, 0, 0), False),
        ((3, 3, 3), (2, 2, 1), (1, 1, 1), False),
        ((2, 2, 2), (2, 2, 2), (0, 0, 0), True),
    ],
)
def test_gradcheck_tiny(kernel, stride, padding, transposed):
    be, coords, feats = make_input(n=40, extent=4, cin=2, seed=11)
    x = be.sparse_tensor(coords, feats)
    if transposed:
        x = be.conv3d(
            x, rand_weight(kernel, 2, 2), None, kernel_size=kernel, stride=stride, padding=padding, transposed=False
        )
    w = rand_weight(kernel, 2, 3).requires_grad_()
    f = x.feats.detach().clone().requires_grad_()

    def fn(feats: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
        return be.conv3d(
            x.replace(feats), weight, None, kernel_size=kernel, stride=stride, padding=padding, transposed=transposed
        ).feats

    assert torch.autograd.gradcheck(fn, (f, w))


def test_float32_agrees_with_float64_and_bias_is_added():
    be, coords, feats = make_input(n=2000, extent=20, cin=16, seed=8)
    w = rand_weight((3, 3, 3), 16, 16)
    bias = torch.randn(16, dtype=torch.float64)
    kw = {"kernel_size": (3, 3, 3), "stride": (1, 1, 1), "padding": (0, 0, 0), "transposed": False}
    ref = be.conv3d(be.sparse_tensor(coords, feats), w, bias, **kw).feats
    out = be.conv3d(be.sparse_tensor(coords, feats.float()), w.float(), bias.float(), **kw).feats
    assert out.dtype == torch.float32
    torch.testing.assert_close(out.double(), ref, rtol=1e-5, atol=1e-5)
    nobias = be.conv3d(be.sparse_tensor(coords, feats), w, None, **kw).feats
    torch.testing.assert_close(ref - nobias, bias.expand_as(ref))


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a.detach().double() - b.detach().double()).norm() / b.detach().double().norm())


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_low_precision_dtypes_and_autocast(dtype):
    be, coords, feats = make_input(n=3000, extent=20, cin=32, seed=9, dtype=torch.float32)
    w = rand_weight((3, 3, 3), 32, 32, dtype=torch.float32) / 10
    kw = {"kernel_size": (3, 3, 3), "stride": (1, 1, 1), "padding": (0, 0, 0), "transposed": False}
    ref = be.conv3d(be.sparse_tensor(coords, feats), w, None, **kw).feats
    low = be.conv3d(be.sparse_tensor(coords, feats.to(dtype)), w.to(dtype), None, **kw).feats
    assert low.dtype == dtype and _rel(low, ref) < 1e-2
    fs = feats.clone().requires_grad_()
    ws = w.clone().requires_grad_()
    with torch.autocast("cpu", dtype=dtype):
        out = be.conv3d(be.sparse_tensor(coords, fs), ws, None, **kw)
        down = be.conv3d(
            out, w[:8].contiguous(), None, kernel_size=(2, 2, 2), stride=(2, 2, 2), padding=(0, 0, 0), transposed=False
        )
    assert out.feats.dtype == dtype and down.feats.dtype == dtype
    assert _rel(out.feats, ref) < 1e-2
    out.feats.float().square().sum().backward()
    fr, wr = feats.clone().requires_grad_(), w.clone().requires_grad_()
    be.conv3d(be.sparse_tensor(coords, fr), wr, None, **kw).feats.square().sum().backward()
    assert ws.grad is not None and ws.grad.dtype == torch.float32 and fs.grad is not None
    assert _rel(ws.grad, wr.grad) < 2e-2 and _rel(fs.grad, fr.grad) < 2e-2


def test_deterministic_mode_is_bitwise_reproducible_and_equal_in_value():
    be, coords, feats = make_input(n=3000, extent=20, cin=8, seed=10, dtype=torch.float32)
    det = NativeBackend(deterministic=True)
    w = rand_weight((3, 3, 3), 8, 8, dtype=torch.float32)
    kw = {"kernel_size": (3, 3, 3), "stride": (1, 1, 1), "padding": (0, 0, 0), "transposed": False}

    def run(b: NativeBackend) -> tuple[torch.Tensor, torch.Tensor]:
        f = feats.clone().requires_grad_()
        y = b.conv3d(b.sparse_tensor(coords, f), w, None, **kw).feats
        y.sum().backward()
        assert f.grad is not None
        return y.detach(), f.grad

    a, b = run(det), run(det)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    c = run(be)
    torch.testing.assert_close(a[0], c[0], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(a[1], c[1], rtol=1e-5, atol=1e-5)


SUBM = {"kernel_size": (3, 3, 3), "stride": (1, 1, 1), "padding": (0, 0, 0), "transposed": False}


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32, torch.bfloat16])
def test_backward_is_right_whatever_ran_in_the_shared_workspace_since_the_forward(dtype):
    """Every conv shares the workspace buffers: another conv between a forward and its backward
    (here a wider one, so the buffers also grow and move) must not change the gradients."""
    be, coords, feats = make_input(n=1500, extent=14, cin=5, seed=12)
    w = rand_weight((3, 3, 3), 5, 6) / 5
    g = torch.Generator().manual_seed(13)
    upstream = torch.randn(coords.shape[0], 6, generator=g, dtype=torch.float64)
    fd, wd = feats.clone().requires_grad_(), w.clone().requires_grad_()
    ref = dense_subm(coords, fd, wd, (3, 3, 3))
    ref_grads = torch.autograd.grad(ref, (fd, wd), upstream)
    tol = 1e-10 if dtype == torch.float64 else (1e-4 if dtype == torch.float32 else 3e-2)
    for intervene in (False, True):
        fs = feats.to(dtype).requires_grad_()
        ws = w.to(dtype).requires_grad_()
        x = be.sparse_tensor(coords, fs)
        y = be.conv3d(x, ws, None, **SUBM)
        if intervene:
            wide = torch.randn(5, 40, generator=g, dtype=torch.float64).to(dtype)
            be.conv3d(
                be.sparse_tensor(coords, fs.detach() @ wide), rand_weight((3, 3, 3), 40, 40).to(dtype), None, **SUBM
            )
        gs = torch.autograd.grad(y.feats, (fs, ws), upstream.to(dtype))
        torch.testing.assert_close(y.feats.double(), ref.detach(), rtol=tol, atol=tol * 10)
        for a, b in zip(gs, ref_grads, strict=True):
            assert float((a.double() - b).norm() / b.norm()) < tol


def test_deterministic_backward_is_bitwise_stable_across_an_unrelated_conv():
    """A backward right after its forward and one after an unrelated conv agree bitwise."""
    _be, coords, feats = make_input(n=2500, extent=18, cin=8, seed=14, dtype=torch.float32)
    det = NativeBackend(deterministic=True)
    w = rand_weight((3, 3, 3), 8, 8, dtype=torch.float32)

    def run(intervene: bool) -> tuple[torch.Tensor, torch.Tensor]:
        f = feats.clone().requires_grad_()
        wr = w.clone().requires_grad_()
        y = det.conv3d(det.sparse_tensor(coords, f), wr, None, **SUBM).feats
        if intervene:
            det.conv3d(det.sparse_tensor(coords, feats + 1), w, None, **SUBM)
        y.square().sum().backward()
        assert f.grad is not None and wr.grad is not None
        return f.grad, wr.grad

    a, b = run(False), run(True)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])


def test_forward_under_inference_mode() -> None:
    """Evaluation runs under torch.inference_mode: inference tensors carry no version counter."""
    from lidarseg_cli.backends import nn as snn
    from lidarseg_cli.backends.native import backend

    gen = torch.Generator().manual_seed(0)
    coords = torch.unique(torch.randint(0, 6, (60, 3), generator=gen), dim=0)
    coords = torch.cat([torch.zeros(len(coords), 1, dtype=coords.dtype), coords], 1).int()
    conv = snn.Conv3d(3, 5, 3)
    feats = torch.randn(len(coords), 3, generator=gen)
    expected = conv(backend.sparse_tensor(coords, feats)).feats
    with torch.inference_mode():
        got = conv(backend.sparse_tensor(coords, feats.clone())).feats  # an inference tensor
    torch.testing.assert_close(got, expected)


def test_workspace_made_under_inference_mode_is_reused_outside_it() -> None:
    """eval (inference_mode) first, then no-grad/TTA or training in the same process."""
    from lidarseg_cli.backends import nn as snn
    from lidarseg_cli.backends.native import backend
    from lidarseg_cli.backends.native.conv import WORKSPACE

    WORKSPACE.clear()
    gen = torch.Generator().manual_seed(1)
    coords = torch.unique(torch.randint(0, 6, (80, 3), generator=gen), dim=0)
    coords = torch.cat([torch.zeros(len(coords), 1, dtype=coords.dtype), coords], 1).int()
    conv = snn.Conv3d(3, 4, 3)
    feats = torch.randn(len(coords), 3, generator=gen)
    with torch.inference_mode():
        first = conv(backend.sparse_tensor(coords, feats.clone())).feats.clone()
    with torch.no_grad():
        again = conv(backend.sparse_tensor(coords, feats)).feats
    torch.testing.assert_close(again, first)
    out = conv(backend.sparse_tensor(coords, feats)).feats
    out.sum().backward()
    assert conv.weight.grad is not None


@pytest.mark.parametrize(
    ("kernel", "stride", "transposed"), [((3, 3, 3), (1, 1, 1), False), ((2, 2, 2), (2, 2, 2), True)]
)
def test_padded_low_precision_layout_equals_the_plain_one(monkeypatch, kernel, stride, transposed):
    """bfloat16 GEMMs run on segments padded to bucketed row counts; the padding adds exact zeros."""
    from lidarseg_cli.backends.native import conv

    assert [conv.bucket_rows(c) for c in (1, 32, 33, 255, 256, 257, 1000)] == [32, 32, 64, 256, 256, 288, 1024]
    be, coords, feats = make_input(n=1200, extent=12, cin=6, seed=15, dtype=torch.float32)
    w = rand_weight(kernel, 6, 5, dtype=torch.float32).bfloat16()
    upstream = torch.randn(coords.shape[0], 5, generator=torch.Generator().manual_seed(16)).bfloat16()

    def run() -> tuple[torch.Tensor, ...]:
        fs, ws = feats.bfloat16().requires_grad_(), w.clone().requires_grad_()
        x = be.sparse_tensor(coords, fs)
        if transposed:  # down then up: the transposed conv runs on the strided map's adjoint
            x = be.conv3d(x, torch.ones(8, 6, 6).bfloat16(), None, kernel_size=2, stride=2, padding=0, transposed=False)
        y = be.conv3d(x, ws, None, kernel_size=kernel, stride=stride, padding=(0, 0, 0), transposed=transposed)
        y.feats.backward(upstream)
        assert fs.grad is not None and ws.grad is not None
        return y.feats.detach(), fs.grad, ws.grad

    padded = run()
    km = be.kernel_map(be.sparse_tensor(coords, feats), (3, 3, 3), (1, 1, 1), (0, 0, 0), False)[0]
    lay = conv.layout(km, feats.bfloat16())
    assert lay.rows == sum(conv.bucket_rows(c) for _, _, c in km.segments)
    assert lay.counts == tuple(c for _, _, c in km.segments) and lay.widest == conv.bucket_rows(max(lay.counts))
    assert all(c == conv.bucket_rows(c0) for (_, _, c), (_, _, c0) in zip(lay.segments, km.segments, strict=True))
    monkeypatch.setattr(conv, "needs_padding", lambda like: False)
    plain = run()
    for a, b in zip(padded, plain, strict=True):
        torch.testing.assert_close(a.float(), b.float(), rtol=1e-2, atol=1e-2)
    assert torch.equal(padded[0], plain[0])  # the forward rows do not depend on the row count


def test_conv_hot_path_on_cached_maps_makes_no_host_sync_calls(monkeypatch) -> None:
    """Once a level's maps exist, forward and backward call no .item()/.tolist()/nonzero/bool(tensor)
    (each would synchronise the host on CUDA; tests/cuda checks the same with the CUDA sync debugger)."""
    be, coords, feats = make_input(n=800, extent=10, cin=4, seed=17, dtype=torch.float32)
    w = rand_weight((3, 3, 3), 4, 4, dtype=torch.float32).requires_grad_()
    wd = rand_weight((2, 2, 2), 4, 4, seed=3, dtype=torch.float32).requires_grad_()
    x = be.sparse_tensor(coords, feats.requires_grad_())

    def step(dtype: torch.dtype | None) -> None:
        with torch.autocast("cpu", dtype=dtype or torch.bfloat16, enabled=dtype is not None):
            y = be.conv3d(x, w, None, **SUBM)
            d = be.conv3d(y, wd, None, kernel_size=2, stride=2, padding=0, transposed=False)
            u = be.conv3d(d, wd, None, kernel_size=2, stride=2, padding=0, transposed=True)
        (u.feats.float().square().sum() + y.feats.float().sum()).backward()

    for dtype in (None, torch.bfloat16):
        step(dtype)  # builds the maps and the layouts

    def sync(*_a, **_k):
        raise AssertionError("host sync in the conv hot path")

    for name in ("item", "tolist", "nonzero", "__bool__", "__int__", "__float__"):
        monkeypatch.setattr(torch.Tensor, name, sync)
    monkeypatch.setattr(torch, "nonzero", sync)
    for dtype in (None, torch.bfloat16):
        step(dtype)
