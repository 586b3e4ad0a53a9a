"""The spconv adapter against the native backend on a real scan: ops, a whole MinkUNet, the race.

Skipped when spconv is not installed (``pip install -e ./plugins/lidarseg-spconv`` pulls spconv 2.3.8).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

spconv = pytest.importorskip("spconv", reason="spconv 2.3.8 not installed: pip install -e ./plugins/lidarseg-spconv")

from lidarseg_spconv import (  # noqa: E402
    SpconvBackend,
    from_spconv_module_weight,
    from_spconv_weight,
    to_spconv_module_weight,
    to_spconv_weight,
)
from lidarseg_spconv.openmp import set_threads  # noqa: E402

from lidarseg_cli.backends.native import NativeBackend  # noqa: E402
from lidarseg_cli.backends.points import pack_keys, voxelize  # noqa: E402
from lidarseg_cli.bench.ops import DEFAULT_SCAN  # noqa: E402

pytestmark = pytest.mark.skipif(not DEFAULT_SCAN.exists(), reason=f"real scan {DEFAULT_SCAN} not present")


@pytest.fixture(scope="module")
def points() -> torch.Tensor:
    return torch.from_numpy(np.fromfile(DEFAULT_SCAN, dtype=np.float32).reshape(-1, 4))


@pytest.fixture(autouse=True)
def two_threads():
    previous = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(previous)


def _run(be, coords, feats, weight, ops):
    """Apply ``ops`` (a list of conv kwargs), return coords/feats sorted by key and grads for a fixed upstream."""
    f = feats.clone().requires_grad_()
    w = [t.clone().requires_grad_() for t in weight]
    x = be.sparse_tensor(coords, f)
    for spec, wt in zip(ops, w, strict=True):
        x = be.conv3d(x, wt, None, **spec)
    order = torch.argsort(pack_keys(x.coords))
    g = torch.randn(x.feats.shape, generator=torch.Generator().manual_seed(0))
    upstream = torch.empty_like(g)
    upstream[order] = g  # the same upstream gradient per output coordinate on both backends
    (x.feats * upstream).sum().backward()
    return x.coords[order], x.feats[order].detach(), f.grad, [t.grad for t in w]


def _spec(k, s=(1, 1, 1), p=(0, 0, 0), transposed=False):
    return {"kernel_size": k, "stride": s, "padding": p, "transposed": transposed}


CASES = {
    "subm_k3": [_spec((3, 3, 3))],
    "subm_anisotropic_133": [_spec((1, 3, 3))],
    "subm_anisotropic_313": [_spec((3, 1, 3))],
    "subm_1x1": [_spec((1, 1, 1))],
    "down_k2s2": [_spec((2, 2, 2), (2, 2, 2))],
    "down_k2s2_then_inverse": [_spec((2, 2, 2), (2, 2, 2)), _spec((2, 2, 2), (2, 2, 2), transposed=True)],
    "down_k3s2p1": [_spec((3, 3, 3), (2, 2, 2), (1, 1, 1))],
    "down_k3s2p1_then_inverse": [
        _spec((3, 3, 3), (2, 2, 2), (1, 1, 1)),
        _spec((3, 3, 3), (2, 2, 2), (1, 1, 1), transposed=True),
    ],
    "down_anisotropic_k3_s221_p1": [_spec((3, 3, 3), (2, 2, 1), (1, 1, 1))],
}


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).abs().max() / b.abs().max().clamp_min(1e-12))


@pytest.mark.parametrize("case", list(CASES))
def test_op_parity_with_native_on_real_scan(points, case):
    coords = voxelize(points, 0.2).coords
    ops = CASES[case]
    g = torch.Generator().manual_seed(1)
    channels = [16, 24, 8]
    feats = torch.randn(coords.shape[0], channels[0], generator=g)
    weights = [
        torch.randn(math.prod(spec["kernel_size"]), channels[i], channels[i + 1], generator=g) * 0.2
        for i, spec in enumerate(ops)
    ]
    nc, nf, ndx, ndw = _run(NativeBackend(), coords, feats, weights, ops)
    sc, sf, sdx, sdw = _run(SpconvBackend(), coords, feats, weights, ops)
    assert torch.equal(nc, sc), "output coordinates differ"
    assert _rel(sf, nf) <= 1e-5
    assert _rel(sdx, ndx) <= 1e-5
    for a, b in zip(sdw, ndw, strict=True):
        assert _rel(a, b) <= 1e-5


def test_scatter_race_raw_spconv_wrong_at_two_threads_adapter_right(points):
    """spconv's raw CPU conv at 2 threads corrupts rows; the adapter (pinned to 1 thread) does not."""
    coords = voxelize(points, 0.05).coords
    g = torch.Generator().manual_seed(3)
    feats = torch.randn(coords.shape[0], 32, generator=g)
    weight = torch.randn(27, 32, 32, generator=g) * 0.1
    spec = _spec((3, 3, 3))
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
        for _ in range(5):  # a race: a few tries make a clean run at 2 threads vanishingly unlikely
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
    ref = native.conv3d(native.sparse_tensor(coords, feats), w, None, **_spec(kernel)).feats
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
    from lidarseg_cli.data.batch import collate
    from lidarseg_cli.models import create_model

    torch.manual_seed(0)
    labels = torch.randint(0, 19, (points.shape[0],)).numpy()
    batch = collate([{"points": points.numpy(), "labels": labels}])
    model = create_model("minkunet", "34-w32", num_classes=19, voxel_size=0.4)
    results = {}
    for name, be in (("native", NativeBackend()), ("spconv", SpconvBackend())):
        model.zero_grad(set_to_none=True)
        logits = model.forward(batch, backend=be)
        loss = model.loss(logits, batch.labels)
        loss.backward()
        grads = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
        results[name] = (logits.detach(), grads)
    (ln, gn), (ls, gs) = results["native"], results["spconv"]
    assert _rel(ls, ln) <= 1e-4
    assert gn.keys() == gs.keys() and len(gn) > 100
    # "Within float32 rounding" is measured, not assumed: the native float32 gradients' own error
    # against a float64 native run sets the scale, and spconv must stay on that scale.
    import copy

    model64 = copy.deepcopy(model).double()
    model64.zero_grad(set_to_none=True)
    batch64 = collate([{"points": points.numpy().astype("float64"), "labels": labels}])
    batch64.points = batch64.points.double()
    loss64 = model64.loss(model64.forward(batch64, backend=NativeBackend()), batch64.labels)
    loss64.backward()
    g64 = {n: p.grad for n, p in model64.named_parameters() if p.grad is not None}
    flat64 = torch.cat([g64[k].flatten() for k in gn])
    flat_n = torch.cat([gn[k].flatten() for k in gn]).double()
    flat_s = torch.cat([gs[k].flatten() for k in gn]).double()
    native_err = float((flat_n - flat64).norm() / flat64.norm())
    spconv_err = float((flat_s - flat64).norm() / flat64.norm())
    assert native_err < 1e-2, native_err
    assert spconv_err <= 4 * native_err + 1e-6, (
        f"spconv gradients are {spconv_err:.2e} from float64, native float32 only {native_err:.2e}"
    )


def test_capabilities_refuse_bf16_autocast(points):
    be = SpconvBackend()
    caps = be.capabilities()
    assert caps.available and "float32" in caps.dtypes and "bfloat16" not in caps.dtypes
    coords = voxelize(points, 0.5).coords
    x = be.sparse_tensor(coords, torch.randn(coords.shape[0], 4))
    from lidarseg_cli.errors import BackendError

    with torch.autocast("cpu", dtype=torch.bfloat16), pytest.raises(BackendError, match="autocast"):
        be.conv3d(x, torch.randn(27, 4, 4), None, **_spec((3, 3, 3)))
