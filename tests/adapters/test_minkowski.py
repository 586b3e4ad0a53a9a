"""The MinkowskiEngine adapter: offset-order conversion (always) and parity with native (when ME is built).

ME 0.5.4 has no wheels: ``bash plugins/lidarseg-minkowski/build.sh`` builds it CPU-only into its own
venv (``/tmp/me-venv``), where this file runs in full (``/tmp/me-venv/bin/python -m pytest
tests/adapters/test_minkowski.py``). Elsewhere the tests that need ME skip with that reason. An ME that
is installed but not importable is a failure, not a skip.
"""

from __future__ import annotations

import importlib.util

import pytest
import torch
from helpers import OP_CASES, assert_minkunet_parity, assert_op_parity, conv_spec
from lidarseg_minkowski import MinkowskiBackend, from_me_weight, me_offset_permutation, to_me_weight

from lidarseg_cli.backends.native import NativeBackend
from lidarseg_cli.backends.points import voxelize
from lidarseg_cli.errors import BackendError

HAS_ME = importlib.util.find_spec("MinkowskiEngine") is not None
needs_me = pytest.mark.skipif(
    not HAS_ME, reason="MinkowskiEngine 0.5.4 not built here: bash plugins/lidarseg-minkowski/build.sh"
)


def test_offset_permutation_first_coordinate_fastest():
    kernel = (2, 3, 4)
    perm = me_offset_permutation(kernel)
    assert sorted(perm.tolist()) == list(range(24))
    for me_index, canon in enumerate(perm.tolist()):
        d0, rest = divmod(canon, 12)
        d1, d2 = divmod(rest, 4)
        assert me_index == d0 + 2 * (d1 + 3 * d2)  # ME: first coordinate fastest
    w = torch.randn(24, 3, 5)
    assert torch.equal(from_me_weight(to_me_weight(w, kernel), kernel), w)
    assert torch.equal(to_me_weight(w, (1, 1, 1))[:1], w[:1])


def test_unavailable_reports_reason_and_build_script():
    caps = MinkowskiBackend().capabilities()
    if HAS_ME:
        assert caps.available and caps.dtypes == ("float32",), caps.reason
    else:
        assert not caps.available and "build.sh" in caps.reason


@needs_me
@pytest.mark.parametrize("case", list(OP_CASES))
def test_op_parity_with_native_on_real_scan(points, case):
    """Forward, input-feature and weight gradients of subm/strided/transposed convs within 1e-5."""
    errors = assert_op_parity(MinkowskiBackend(), points, OP_CASES[case])
    print(case, {k: f"{v:.1e}" for k, v in errors.items()})


@needs_me
def test_whole_minkunet_forward_backward_parity(points):
    errors = assert_minkunet_parity(points, MinkowskiBackend())
    print({k: f"{v:.2e}" for k, v in errors.items()})


@needs_me
@pytest.mark.parametrize(
    ("kernel", "padding"), [((3, 3, 3), (0, 0, 0)), ((2, 2, 2), (1, 1, 1)), ((3, 3, 3), (1, 1, 0))]
)
def test_padding_me_cannot_express_is_refused(points, kernel, padding):
    """ME's kernel region is fixed (-(k//2)..k//2 odd, 0..k-1 even): other paddings raise, native runs them."""
    coords = voxelize(points, 0.5).coords
    feats = torch.randn(coords.shape[0], 4)
    weight = torch.randn(kernel[0] * kernel[1] * kernel[2], 4, 4)
    spec = conv_spec(kernel, (2, 2, 2), padding)
    native = NativeBackend()
    native.conv3d(native.sparse_tensor(coords, feats), weight, None, **spec)
    be = MinkowskiBackend()
    with pytest.raises(BackendError, match="cannot express"):
        be.conv3d(be.sparse_tensor(coords, feats), weight, None, **spec)


@needs_me
def test_transposed_conv_must_invert_the_downsampling_like_native(points):
    """ME would run a transposed conv of any kernel between two levels; the adapter refuses as native does."""
    coords = voxelize(points, 0.5).coords
    feats = torch.randn(coords.shape[0], 4)
    down = conv_spec((3, 3, 3), (2, 2, 2), (1, 1, 1))
    wrong_up = conv_spec((2, 2, 2), (2, 2, 2), transposed=True)
    for be in (NativeBackend(), MinkowskiBackend()):
        x = be.conv3d(be.sparse_tensor(coords, feats), torch.randn(27, 4, 4), None, **down)
        with pytest.raises(BackendError, match="does not match the strided conv"):
            be.conv3d(x, torch.randn(8, 4, 4), None, **wrong_up)


@needs_me
def test_thread_count_and_global_rng_left_alone(points):
    """Raw ME resets OpenMP threads when a coordinate manager is built; the adapter keeps them (and the RNG)."""
    me = MinkowskiBackend().library()
    from MinkowskiCoordinateManager import CPU_COUNT  # ME puts its own directory on sys.path

    seen = set()
    for _ in range(3):  # the first manager of a process may not show it; later ones do
        for n in (1, 2):
            torch.set_num_threads(n)
            me.CoordinateManager(D=3)
            seen.add((n, torch.get_num_threads()))
    assert any(n != got for n, got in seen), f"raw ME no longer resets threads (CPU_COUNT={CPU_COUNT}): {seen}"
    coords = voxelize(points, 0.5).coords
    for n in (1, 2):
        torch.set_num_threads(n)
        be = MinkowskiBackend()
        rng = torch.get_rng_state()
        x = be.sparse_tensor(coords, torch.ones(coords.shape[0], 4, requires_grad=True))
        for spec in OP_CASES["down_k3s2p1_then_inverse"]:
            x = be.conv3d(x, torch.ones(27, 4, 4, requires_grad=True), None, **spec)
        x.feats.sum().backward()  # ME's backward runs outside the adapter's calls
        assert torch.get_num_threads() == n
        assert torch.equal(torch.get_rng_state(), rng), "the adapter drew from torch's global RNG"


@needs_me
def test_float32_only_autocast_refused(points):
    be = MinkowskiBackend()
    coords = voxelize(points, 0.5).coords
    x = be.sparse_tensor(coords, torch.randn(coords.shape[0], 4))
    with torch.autocast("cpu", dtype=torch.bfloat16), pytest.raises(BackendError, match="autocast"):
        be.conv3d(x, torch.randn(27, 4, 4), None, **conv_spec((3, 3, 3)))
    with pytest.raises(BackendError, match="float32"):
        be.sparse_tensor(coords, torch.randn(coords.shape[0], 4, dtype=torch.float64))
    with pytest.raises(BackendError, match="weight"):
        be.conv3d(x, torch.randn(27, 4, 4, dtype=torch.float64), None, **conv_spec((3, 3, 3)))
