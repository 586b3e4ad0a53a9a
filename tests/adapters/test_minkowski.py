"""The MinkowskiEngine adapter: offset-order conversion (always) and parity with native (when ME is built)."""

from __future__ import annotations

import importlib.util
import math

import pytest
import torch
from lidarseg_minkowski import MinkowskiBackend, from_me_weight, me_offset_permutation, to_me_weight

HAS_ME = importlib.util.find_spec("MinkowskiEngine") is not None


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
        assert caps.available and caps.dtypes == ("float32",)
    else:
        assert not caps.available and "build.sh" in caps.reason


@pytest.mark.skipif(not HAS_ME, reason="MinkowskiEngine 0.5.4 not built here: plugins/lidarseg-minkowski/build.sh")
@pytest.mark.parametrize(
    "spec",
    [((3, 3, 3), (1, 1, 1), (0, 0, 0)), ((2, 2, 2), (2, 2, 2), (0, 0, 0)), ((3, 3, 3), (2, 2, 2), (1, 1, 1))],
)
def test_parity_with_native(spec):
    from lidarseg_cli.backends.native import NativeBackend

    kernel, stride, padding = spec
    g = torch.Generator().manual_seed(0)
    coords = torch.unique(torch.randint(0, 12, (600, 3), generator=g), dim=0)
    coords = torch.cat([torch.zeros(coords.shape[0], 1, dtype=coords.dtype), coords], 1).int()
    feats = torch.randn(coords.shape[0], 4, generator=g)
    w = torch.randn(math.prod(kernel), 4, 6, generator=g)
    kw = {"kernel_size": kernel, "stride": stride, "padding": padding, "transposed": False}
    nb, mb = NativeBackend(), MinkowskiBackend()
    threads = torch.get_num_threads()
    yn = nb.conv3d(nb.sparse_tensor(coords, feats), w, None, **kw)
    ym = mb.conv3d(mb.sparse_tensor(coords, feats), w, None, **kw)
    assert torch.get_num_threads() == threads
    assert torch.equal(yn.coords, ym.coords)
    torch.testing.assert_close(ym.feats, yn.feats, rtol=1e-5, atol=1e-5)
