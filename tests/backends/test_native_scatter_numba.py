"""The numba CSR scatter equals ``index_add_`` bit for bit, and convolutions through it match dense float64."""

from __future__ import annotations

import multiprocessing

import numpy as np
import pytest
import torch
from backends.dense_reference import dense_strided, dense_subm, dense_transposed
from backends.test_native_conv import make_input, rand_weight
from helpers import kitti_scan

from lidarseg_cli.backends.native import NativeBackend, scatter_numba

pytest.importorskip("numba")


def random_scatter(rows: int, targets: int, cols: int, dtype: torch.dtype, seed: int = 0):
    """Source rows, their target rows (repeats, gaps and untouched targets) and a non-zero start."""
    g = torch.Generator().manual_seed(seed)
    index = torch.randint(0, max(1, targets - 3), (rows,), generator=g)  # the last targets get nothing
    src = (torch.randn(rows, cols, generator=g) * 10 ** torch.randint(-3, 4, (rows, 1), generator=g)).to(dtype)
    out = torch.randn(targets, cols, generator=g).to(dtype)
    return out, index, src


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("cols", [1, 3, 16, 32, 67, 128])
def test_csr_scatter_equals_index_add_bit_for_bit(dtype: torch.dtype, cols: int) -> None:
    out, index, src = random_scatter(5000, 1200, cols, dtype)
    expect = out.clone().index_add_(0, index, src)
    csr = scatter_numba.build_csr(index, out.shape[0])
    scatter_numba.scatter_add(out, src, csr)
    assert torch.equal(bits(out), bits(expect))


def bits(t: torch.Tensor) -> torch.Tensor:
    """The raw bit patterns (so that NaNs compare, and -0.0 differs from 0.0)."""
    return t.view(torch.int16 if t.element_size() == 2 else torch.int32)


def test_bfloat16_special_values_convert_like_torch() -> None:
    """NaN, infinities, overflow to infinity and round-to-nearest-even ties: what torch gives."""
    values = [float("nan"), float("inf"), -float("inf"), 3.0e38, 3.0e38, 1.0, 2.0**-8, 2.0**-9, -0.0, 1e-40]
    src = torch.tensor(values, dtype=torch.float32).to(torch.bfloat16).view(-1, 1).repeat(1, 8)
    index = torch.tensor([0, 1, 2, 3, 3, 4, 4, 5, 5, 6])  # 3.0e38 + 3.0e38 overflows; 1 + 2^-8 is a tie
    out = torch.zeros(8, 8, dtype=torch.bfloat16)
    expect = out.clone().index_add_(0, index, src)
    scatter_numba.scatter_add(out, src, scatter_numba.build_csr(index, 8))
    assert torch.equal(out.isnan(), expect.isnan()) and bool(out[0].isnan().all())  # NaN payloads may differ
    assert torch.equal(bits(out[1:]), bits(expect[1:]))


def test_thread_counts_and_repeats_give_the_same_bits() -> None:
    out, index, src = random_scatter(40_000, 9000, 32, torch.float32, seed=1)
    csr = scatter_numba.build_csr(index, out.shape[0])
    results = []
    before = torch.get_num_threads()
    try:
        for threads in (1, 2, 1, 2):
            torch.set_num_threads(threads)
            o = out.clone()
            scatter_numba.scatter_add(o, src, csr)
            results.append(o)
    finally:
        torch.set_num_threads(before)
    assert all(torch.equal(r, results[0]) for r in results)
    assert csr.bounds(4).tolist()[0] == 0 and csr.bounds(4).tolist()[-1] == out.shape[0]
    pairs = np.diff(csr.crow[csr.bounds(4)])
    assert pairs.max() - pairs.min() <= 0.05 * pairs.sum()  # blocks of about equal work


def test_a_numba_that_cannot_compile_the_kernels_falls_back_with_one_warning(monkeypatch: pytest.MonkeyPatch) -> None:
    from lidarseg_cli.backends.native import scatter_kernels

    def cannot_compile(*args: object) -> None:
        raise TypeError("Failed in nopython mode pipeline (step: nopython frontend)")  # numba's typing error

    monkeypatch.setattr(scatter_kernels, "blocks_float32", cannot_compile)  # numba compiles on the first call
    scatter_numba._kernels.cache_clear()
    try:
        with pytest.warns(UserWarning, match="cannot compile the native scatter"):
            assert not scatter_numba.wanted(torch.zeros(10, 4), torch.zeros(scatter_numba.MIN_ROWS, 4))
        assert not scatter_numba.wanted(torch.zeros(10, 4), torch.zeros(scatter_numba.MIN_ROWS, 4))  # no new warning
    finally:
        monkeypatch.undo()
        scatter_numba._kernels.cache_clear()
    assert scatter_numba.wanted(torch.zeros(10, 4), torch.zeros(scatter_numba.MIN_ROWS, 4))


def test_torch_keeps_its_thread_count(tmp_path) -> None:
    """numba's OpenMP pool starts with every core; a one-thread process (a DDP rank) must stay at one."""
    import subprocess
    import sys

    code = (
        "import torch; torch.set_num_threads(1)\n"
        "from lidarseg_cli.backends.native import scatter_numba as sn\n"
        "i = torch.randint(0, 900, (sn.MIN_ROWS,)); s = torch.randn(sn.MIN_ROWS, 4); o = torch.zeros(900, 4)\n"
        "sn.scatter_add(o, s, sn.build_csr(i, 900)); print(torch.get_num_threads())\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "1"


def test_wanted_only_where_the_kernel_applies(monkeypatch: pytest.MonkeyPatch) -> None:
    big = scatter_numba.MIN_ROWS
    f32 = torch.zeros(10, 4), torch.zeros(big, 4)
    assert scatter_numba.wanted(*f32)
    assert scatter_numba.wanted(torch.zeros(10, 4, dtype=torch.bfloat16), torch.zeros(big, 4, dtype=torch.bfloat16))
    assert not scatter_numba.wanted(torch.zeros(10, 4), torch.zeros(big - 1, 4))  # small: index_add_
    assert not scatter_numba.wanted(torch.zeros(10, 4, dtype=torch.float64), torch.zeros(big, 4, dtype=torch.float64))
    assert not scatter_numba.wanted(torch.zeros(10, 4, dtype=torch.float16), torch.zeros(big, 4, dtype=torch.float16))
    assert not scatter_numba.wanted(torch.zeros(10, 4), torch.zeros(big, 8)[:, ::2])  # not contiguous
    assert not scatter_numba.wanted(torch.zeros(10, 4, device="meta"), torch.zeros(big, 4, device="meta"))
    monkeypatch.setenv(scatter_numba.ENV, "torch")
    assert not scatter_numba.wanted(*f32)


def real_level(voxel_size: float = 0.05):
    """A native sparse tensor of the real scan 00/000000 (91,767 voxels at 5 cm), 16 channels."""
    be = NativeBackend()
    points = torch.from_numpy(np.fromfile(kitti_scan(0), dtype=np.float32).reshape(-1, 4)[:, :3].copy())
    vox = be.voxelize(points, voxel_size, None)
    g = torch.Generator().manual_seed(3)
    return be, be.sparse_tensor(vox.coords, torch.randn(vox.coords.shape[0], 16, generator=g))


def conv_step(be, x, weight, spec, autocast: bool):
    """Output and both gradients of one convolution (bfloat16 autocast or float32)."""
    feats = x.feats.clone().requires_grad_()
    w = weight.clone().requires_grad_()
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
        y = be.conv3d(x.replace(feats), w, None, **spec)
    g = torch.Generator().manual_seed(9)
    up = torch.randn(y.feats.shape, generator=g).to(y.feats.dtype)
    dx, dw = torch.autograd.grad(y.feats, (feats, w), up)
    return y.feats, dx, dw


@pytest.mark.parametrize("autocast", [False, True], ids=["float32", "bfloat16"])
def test_real_scan_convolutions_are_bitwise_those_of_index_add(monkeypatch: pytest.MonkeyPatch, autocast: bool) -> None:
    """Submanifold and strided convs on the real scan (≥ MIN_ROWS pairs), forward and both gradients."""
    be, x = real_level()
    g = torch.Generator().manual_seed(5)
    specs = [
        ({"kernel_size": (3, 3, 3), "stride": (1, 1, 1), "padding": (0, 0, 0), "transposed": False}, 27),
        ({"kernel_size": (2, 2, 2), "stride": (2, 2, 2), "padding": (0, 0, 0), "transposed": False}, 8),
    ]
    calls: list[int] = []
    real = scatter_numba.scatter_add
    monkeypatch.setattr(scatter_numba, "scatter_add", lambda o, s, c: (calls.append(s.shape[0]), real(o, s, c)))
    for spec, volume in specs:
        weight = torch.randn(volume, 16, 24, generator=g) / 10
        fast = conv_step(be, x, weight, spec, autocast)
        monkeypatch.setenv(scatter_numba.ENV, "torch")
        plain = conv_step(be, x, weight, spec, autocast)
        monkeypatch.delenv(scatter_numba.ENV)
        for a, b in zip(fast, plain, strict=True):
            assert torch.equal(a, b)
    assert len(calls) == 4 and min(calls) >= scatter_numba.MIN_ROWS  # forward and dX scatters, both convs


def test_convolutions_through_the_csr_scatter_match_dense_float64(monkeypatch: pytest.MonkeyPatch) -> None:
    """Float32 convs with every scatter forced through numba against float64 dense references."""
    monkeypatch.setattr(scatter_numba, "MIN_ROWS", 0)
    used: list[int] = []
    real = scatter_numba.scatter_add
    monkeypatch.setattr(scatter_numba, "scatter_add", lambda o, s, c: (used.append(1), real(o, s, c)))
    be, coords, feats64 = make_input(cin=3, extent=11, seed=3)
    feats = feats64.float()
    kernel, stride, padding = (3, 3, 3), (2, 2, 2), (1, 1, 1)
    w = rand_weight(kernel, 3, 5).float()
    fs, ws = feats.clone().requires_grad_(), w.clone().requires_grad_()
    fd, wd = feats.double().requires_grad_(), w.double().requires_grad_()
    sub = be.conv3d(be.sparse_tensor(coords, fs), ws, None, kernel_size=kernel, stride=1, padding=0, transposed=False)
    check_float32_against_dense(sub.feats, dense_subm(coords, fd, wd, kernel), (fs, ws), (fd, wd))
    fs, ws = feats.clone().requires_grad_(), w.clone().requires_grad_()
    fd, wd = feats.double().requires_grad_(), w.double().requires_grad_()
    y = be.conv3d(
        be.sparse_tensor(coords, fs), ws, None, kernel_size=kernel, stride=stride, padding=padding, transposed=False
    )
    check_float32_against_dense(
        y.feats, dense_strided(coords, fd, wd, kernel, stride, padding, y.coords), (fs, ws), (fd, wd)
    )
    wt = rand_weight(kernel, 5, 2, seed=4).float()
    ys, wts = y.feats.detach().clone().requires_grad_(), wt.clone().requires_grad_()
    yd, wtd = y.feats.detach().double().requires_grad_(), wt.double().requires_grad_()
    up = be.conv3d(y.replace(ys), wts, None, kernel_size=kernel, stride=stride, padding=padding, transposed=True)
    dense_up = dense_transposed(y.coords, yd, wtd, kernel, stride, padding, coords)
    check_float32_against_dense(up.feats, dense_up, (ys, wts), (yd, wtd))
    assert len(used) == 6  # forward and backward scatter of all three convs went through numba
    first = be.kernel_map(y, kernel, stride, padding, True)[0]
    assert be.kernel_map(y, kernel, stride, padding, True)[0] is first  # the adjoint map is kept, CSR with it


def check_float32_against_dense(out, dense, inputs, dense_inputs, tol: float = 1e-5) -> None:
    """A float32 output and its gradients (for one random upstream) against the float64 dense ones."""
    upstream = torch.randn(dense.shape, generator=torch.Generator().manual_seed(7), dtype=torch.float64)
    torch.testing.assert_close(out.double(), dense, rtol=tol, atol=tol)
    grads = torch.autograd.grad(out, inputs, upstream.float())
    for a, b in zip(grads, torch.autograd.grad(dense, dense_inputs, upstream), strict=True):
        torch.testing.assert_close(a.double(), b, rtol=tol, atol=tol)


def _child_scatters(queue: multiprocessing.Queue) -> None:
    torch.set_num_threads(1)  # as in DataLoader workers: GNU OpenMP (torch's too) cannot start again after fork
    out, index, src = random_scatter(scatter_numba.MIN_ROWS, 500, 8, torch.float32, seed=2)
    queue.put(
        (
            scatter_numba.wanted(out, src),
            torch.equal(out.clone().index_add_(0, index, src), out.index_add_(0, index, src)),
        )
    )


def test_a_process_forked_after_a_parallel_scatter_falls_back_to_index_add() -> None:
    """numba would terminate a forked child that starts GNU OpenMP again: the child uses index_add_."""
    out, index, src = random_scatter(scatter_numba.MIN_ROWS, 500, 8, torch.float32, seed=2)
    scatter_numba.scatter_add(out, src, scatter_numba.build_csr(index, out.shape[0]))  # the parent has launched
    ctx = multiprocessing.get_context("fork")
    queue = ctx.Queue()
    child = ctx.Process(target=_child_scatters, args=(queue,))
    child.start()
    wanted_in_child, ok = queue.get(timeout=60)
    child.join(timeout=60)
    assert child.exitcode == 0 and ok
    assert wanted_in_child is False
    assert scatter_numba.wanted(out, src)  # the parent keeps the fast path
