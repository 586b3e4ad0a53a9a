"""Cylinder3D: parameter count, the backend convs it relies on, preset build, forward/backward, training."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from test_spvcnn import real_batch

from lidarseg_cli.backends import nn as snn
from lidarseg_cli.backends.native import backend
from lidarseg_cli.config.presets import resolve
from lidarseg_cli.data.batch import PointBatch
from lidarseg_cli.errors import ConfigError
from lidarseg_cli.models import count_parameters, create_model, get_family
from lidarseg_cli.models.cylinder3d import DOWN_STRIDES, Cylinder3D
from lidarseg_cli.transforms.grids import CYLINDER3D_GRID

SPEC_PARAMS = 55.9e6


def test_parameter_count_within_one_percent_of_the_spec() -> None:
    model = create_model("cylinder3d", "base", num_classes=19)
    count = count_parameters(model)
    assert count == 55_849_909
    assert math.isclose(count, SPEC_PARAMS, rel_tol=0.01)
    assert count_parameters(model.encoder) == 112_802  # 9-d PointNet + 256→16 compression
    state = model.state_dict()
    assert state["backbone.context.path_a.0.conv.weight"].shape == (9, 16, 32)  # (1,3,3) kernel
    assert state["backbone.down.3.pool.weight"].shape == (27, 512, 512)
    assert state["backbone.head.weight"].shape == (27, 128, 19) and "backbone.head.bias" in state
    assert DOWN_STRIDES == ((2, 2, 2), (2, 2, 2), (2, 2, 1), (2, 2, 1))
    assert get_family("cylinder3d").representation == "voxel"


def _dense_weight(weight: torch.Tensor, kernel: tuple[int, int, int]) -> torch.Tensor:
    """Canonical ``[K, C_in, C_out]`` → torch ``[C_out, C_in, k0, k1, k2]``."""
    return weight.reshape(*kernel, weight.shape[1], weight.shape[2]).permute(4, 3, 0, 1, 2)


@pytest.mark.parametrize("stride", [(2, 2, 2), (2, 2, 1)])
def test_native_strided_k3_conv_and_its_transpose_match_dense_convolution(stride: tuple[int, int, int]) -> None:
    torch.manual_seed(0)
    shape = (7, 6, 5)
    occupied = torch.rand(shape) < 0.35
    coords = torch.nonzero(occupied).to(torch.int32)
    coords = torch.cat([torch.zeros(len(coords), 1, dtype=torch.int32), coords], dim=1)
    feats = torch.randn(len(coords), 3, dtype=torch.float64)
    x = backend.sparse_tensor(coords, feats)
    down = snn.Conv3d(3, 2, 3, stride=stride, padding=1).double()
    y = down(x)
    assert y.stride == stride
    # dense reference on a zero-margin grid (input shifted by 2), so no output site is cut off at the border
    dense = torch.zeros(1, 3, *(n + 4 for n in shape), dtype=torch.float64)
    c = coords[:, 1:].long() + 2
    dense[0, :, c[:, 0], c[:, 1], c[:, 2]] = feats.t()
    ref = F.conv3d(dense, _dense_weight(down.weight, (3, 3, 3)), stride=stride, padding=1)[0]
    shift = torch.tensor([2 // s for s in stride])
    oc = y.coords[:, 1:].long() + shift
    assert torch.allclose(y.feats, ref[:, oc[:, 0], oc[:, 1], oc[:, 2]].t())
    # the sites are exactly the outputs reached by at least one input (unbounded grid, no dropped border)
    occ = (dense.abs().sum(1, keepdim=True) > 0).double()
    reached = F.conv3d(occ, torch.ones(1, 1, 3, 3, 3, dtype=torch.float64), stride=stride, padding=1)[0, 0] > 0
    assert int(reached.sum()) == y.num_sites and bool(reached[oc[:, 0], oc[:, 1], oc[:, 2]].all())
    # unlike a bounded grid of the same size, the (2, 2, 1) pool also dilates along z (sites at −1)
    assert (int(y.coords[:, 3].min()) == -1) == (stride[2] == 1)

    # the transposed conv returns to the finer level's sites (the skip's), as the adjoint
    up = snn.Conv3d(2, 3, 3, stride=stride, padding=1, transposed=True).double()
    g = torch.randn(y.num_sites, 2, dtype=torch.float64)
    z = up(y.replace(g))
    assert z.stride == (1, 1, 1) and torch.equal(z.coords, x.coords)
    probe = torch.randn_like(z.feats)
    lhs = (z.feats * probe).sum()  # <up(g), probe> == <g, down_W'(probe)> with W' the transposed weight
    down_t = snn.Conv3d(3, 2, 3, stride=stride, padding=1).double()
    down_t.weight.data = up.weight.data.transpose(1, 2).contiguous()
    rhs = (down_t(x.replace(probe)).feats * g).sum()
    assert torch.allclose(lhs, rhs)


def test_anisotropic_submanifold_kernels_keep_the_sites() -> None:
    coords = torch.tensor([[0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=torch.int32)
    x = backend.sparse_tensor(coords, torch.eye(4, dtype=torch.float64))
    for kernel, neighbour in (((3, 1, 1), 1), ((1, 3, 1), 2), ((1, 1, 3), 3)):
        conv = snn.Conv3d(4, 4, kernel).double()
        torch.nn.init.zeros_(conv.weight)
        conv.weight.data[0] = torch.eye(4, dtype=torch.float64)  # offset −1 along the kernel's axis
        out = conv(x)
        assert torch.equal(out.coords, coords)
        # site `neighbour` sits at +1 along that axis from the origin, so it receives the origin's feature
        assert out.feats[neighbour].tolist() == [1.0, 0.0, 0.0, 0.0]
        assert float(out.feats.detach().sum()) == 1.0


def _preset_model(**override: object) -> Cylinder3D:
    cfg = resolve("cylinder3d-semantickitti").config
    assert cfg.model.options["grid_size"] == [480, 360, 32]
    options = {"voxel_size": cfg.dataset.voxel_size, "max_voxels": cfg.dataset.max_voxels, **cfg.model.options}
    model = create_model(cfg.model.family, cfg.model.variant, num_classes=19, **{**options, **override})
    assert isinstance(model, Cylinder3D)
    return model


def test_preset_builds_the_reference_grid() -> None:
    model = _preset_model()
    assert model.grid == CYLINDER3D_GRID
    with pytest.raises(ConfigError, match="grid_size"):
        _preset_model(grid_size=[480, 360])
    with pytest.raises(ConfigError, match="unknown Cylinder3D option"):
        _preset_model(depth=3)


def test_forward_backward_on_a_real_scan() -> None:
    torch.manual_seed(0)
    model = _preset_model(grid_size=[96, 72, 12])
    batch = real_batch(0, every=16)
    logits = model(batch, backend)
    assert logits.shape == (batch.points.shape[0], 19) and bool(torch.isfinite(logits).all())
    logits.square().mean().backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and bool(torch.isfinite(p.grad).all()), name
    assert float(model.backbone.down[3].pool.weight.grad.abs().sum()) > 0
    assert float(model.encoder.mlp[1].weight.grad.abs().sum()) > 0
    # every point of one voxel gets that voxel's logits
    voxels, _ = model.voxelize(batch)
    same = voxels.inverse == voxels.inverse[0]
    assert int(same.sum()) >= 1 and torch.allclose(logits[same], logits[same][:1].expand(int(same.sum()), -1))


def test_training_on_majority_vote_voxel_labels_lowers_the_loss() -> None:
    torch.manual_seed(0)
    model = _preset_model(grid_size=[48, 36, 8], max_voxels=1500)
    batch = real_batch(2, every=16)
    optimizer = torch.optim.AdamW(model.parameters(), lr=0.003, weight_decay=0.01, eps=1e-6)
    losses = []
    for _ in range(3):
        optimizer.zero_grad()
        loss = model.training_loss(batch)
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.85 * losses[0], losses


def test_training_loss_needs_labels() -> None:
    model = _preset_model(grid_size=[8, 8, 4])
    batch = PointBatch(torch.randn(30, 4), torch.tensor([0, 30]))
    with pytest.raises(Exception, match="labels"):
        model.training_loss(batch)
