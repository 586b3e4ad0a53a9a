"""The spconv adapter against the native backend on a real scan: ops, a whole MinkUNet, the race.

Skipped when spconv is not installed (``pip install -e ./plugins/lidarseg-spconv`` pulls spconv 2.3.8).
"""

from __future__ import annotations

import math

import pytest
import torch

spconv = pytest.importorskip("spconv", reason="spconv 2.3.8 not installed: pip install -e ./plugins/lidarseg-spconv")

from helpers import OP_CASES, assert_minkunet_parity, assert_op_parity, conv_spec  # noqa: E402
from lidarseg_spconv import (  # noqa: E402
    SpconvBackend,
    from_spconv_module_weight,
    from_spconv_weight,
    to_spconv_module_weight,
    to_spconv_weight,
)
from lidarseg_spconv.openmp import set_threads  # noqa: E402

from lidarseg_cli.backends.native import NativeBackend  # noqa: E402
from lidarseg_cli.backends.points import voxelize  # noqa: E402


@pytest.mark.parametrize("case", list(OP_CASES))
def test_op_parity_with_native_on_real_scan(points, case):
    assert_op_parity(SpconvBackend(), points, OP_CASES[case])


RACE_TRIES = 60


def test_scatter_race_raw_spconv_wrong_at_two_threads_adapter_right(points):
    """spconv's raw CPU conv at 2 threads corrupts rows; the adapter (pinned to 1 thread) does not."""
    coords = voxelize(points, 0.05).coords
    g = torch.Generator().manual_seed(3)
    feats = torch.randn(coords.shape[0], 32, generator=g)
    weight = torch.randn(27, 32, 32, generator=g) * 0.1
    spec = conv_spec((3, 3, 3))
    native = NativeBackend()
    ref = native.conv3d(native.sparse_tensor(coords, feats.double()), weight.double(), None, **spec).feats.float()
    be = SpconvBackend()
    x = be.sparse_tensor(coords, feats)
    plan = be.plan(x, (3, 3, 3), (1, 1, 1), (0, 0, 0), False)[0]
    lib = be.library()
    counts = torch.tensor(plan.counts, dtype=torch.int32)
    filt = to_spconv_weight(weight, (3, 3, 3))
    worst_bad_rows = 0
    try:
        # A race needs both OpenMP threads on a core at once: on a quiet machine one try shows it,
        # with another 2-thread torch job on the 2 cores 5 tries missed it 3 times in 8; the loop
        # stops at the first corrupt result, so the extra tries cost only when the race hides.
        for _ in range(RACE_TRIES):
            set_threads(lib.openmp, 2)
            raw = lib.ops.indice_conv(feats, filt, plan.pairs, counts, coords.shape[0], False, True)
            worst_bad_rows = max(worst_bad_rows, int(((raw - ref).abs().amax(1) > 1e-3).sum()))
            if worst_bad_rows:
                break
    finally:
        set_threads(lib.openmp, 2)
    assert worst_bad_rows > 0, "raw spconv was right at 2 threads: the race workaround may no longer be needed"
    assert torch.get_num_threads() == 2
    out = be.conv3d(x, weight, None, **spec).feats
    assert torch.get_num_threads() == 2, "the adapter must restore the thread count"
    assert float((out - ref).abs().max()) < 1e-4


def test_weight_conversion_layout_and_round_trip():
    kernel = (2, 3, 4)
    w = torch.randn(math.prod(kernel), 5, 7)
    f = to_spconv_weight(w, kernel)
    assert f.shape == (7, 2, 3, 4, 5)
    for d0, d1, d2 in [(0, 0, 0), (1, 2, 3), (0, 1, 2), (1, 0, 3)]:
        kidx = (d0 * 3 + d1) * 4 + d2
        assert torch.equal(f[:, d0, d1, d2, :], w[kidx].t())
    assert torch.equal(from_spconv_weight(f), w)
    w1 = torch.randn(1, 5, 7)
    m1 = to_spconv_module_weight(w1, (1, 1, 1))
    assert m1.shape == (7, 1, 1, 1, 5)
    assert torch.equal(m1.reshape(5, 7), w1[0])  # raw memory holds [C_in, C_out]: spconv's view()
    assert not torch.equal(m1, to_spconv_weight(w1, (1, 1, 1)))
    assert torch.equal(from_spconv_module_weight(m1), w1)
    assert torch.equal(from_spconv_module_weight(to_spconv_module_weight(w, kernel)), w)


@pytest.mark.parametrize("kernel", [(1, 1, 1), (3, 3, 3)])
def test_module_weight_matches_native_through_spconv_modules(points, kernel):
    """Converted weights loaded into spconv's own SubMConv3d give native's result (1×1 trap included)."""
    import spconv.pytorch as sp

    coords = voxelize(points, 0.2).coords
    g = torch.Generator().manual_seed(5)
    feats = torch.randn(coords.shape[0], 6, generator=g)
    w = torch.randn(math.prod(kernel), 6, 10, generator=g)
    native = NativeBackend()
    ref = native.conv3d(native.sparse_tensor(coords, feats), w, None, **conv_spec(kernel)).feats
    shape = (coords[:, 1:].amax(0) + 1).tolist()
    module = sp.SubMConv3d(6, 10, kernel, bias=False, indice_key="t")
    x = sp.SparseConvTensor(feats, coords, shape, 1)
    set_threads((), 1)  # the module path has the scatter race too: one thread
    try:
        with torch.no_grad():
            module.weight.copy_(to_spconv_module_weight(w, kernel))
            out = module(x).features
            assert float((out - ref).abs().max()) < 1e-4
            if kernel == (1, 1, 1):  # the naive KRSC conversion is wrong on spconv's 1×1 module path
                module.weight.copy_(to_spconv_weight(w, kernel))
                assert float((module(x).features - ref).abs().max()) > 1e-2
    finally:
        set_threads((), 2)


def test_whole_minkunet_forward_backward_parity(points):
    assert_minkunet_parity(points, SpconvBackend())


def test_capabilities_refuse_bf16_autocast(points):
    be = SpconvBackend()
    caps = be.capabilities()
    assert caps.available and "float32" in caps.dtypes and "bfloat16" not in caps.dtypes
    coords = voxelize(points, 0.5).coords
    x = be.sparse_tensor(coords, torch.randn(coords.shape[0], 4))
    from lidarseg_cli.errors import BackendError

    with torch.autocast("cpu", dtype=torch.bfloat16), pytest.raises(BackendError, match="autocast"):
        be.conv3d(x, torch.randn(27, 4, 4), None, **conv_spec((3, 3, 3)))
