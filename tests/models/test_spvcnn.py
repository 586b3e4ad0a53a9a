"""SPVCNN: parameter counts, point-voxel fusion ops, preset build, forward/backward and training."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from helpers import SEMANTICKITTI_ROOT, require_test_data

from lidarseg_cli.backends.native import backend
from lidarseg_cli.backends.points import voxelize
from lidarseg_cli.config.presets import resolve
from lidarseg_cli.data.batch import IGNORE_INDEX, PointBatch
from lidarseg_cli.datasets.semantickitti import RAW_IDS
from lidarseg_cli.errors import ConfigError
from lidarseg_cli.models import count_parameters, create_model, get_family
from lidarseg_cli.models.spvcnn import SPVCNN, PointContext, point_to_voxel, voxel_to_point

DATA = SEMANTICKITTI_ROOT / "sequences" / "00"

# exact counts with 19 classes, and the SPEC's rounded targets (within 1 %)
PARAMS = {"w16": (5_449_267, 5.45e6), "w20": (8_793_617, 8.79e6), "w32": (21_778_003, 21.78e6)}


def real_batch(index: int = 0, every: int = 1) -> PointBatch:
    """A real SemanticKITTI scan (optionally every ``every``-th point) with 19-class train ids."""
    path = DATA / "velodyne" / f"{index:06d}.bin"
    require_test_data(path)
    points = np.fromfile(path, dtype=np.float32).reshape(-1, 4)[::every]
    raw = (np.fromfile(DATA / "labels" / f"{index:06d}.label", dtype=np.uint32) & 0xFFFF)[::every]
    lut = np.full(1 << 16, IGNORE_INDEX, dtype=np.int64)
    for train_id, ids in RAW_IDS.items():
        lut[list(ids)] = train_id
    labels = torch.from_numpy(lut[raw])
    return PointBatch(torch.from_numpy(np.ascontiguousarray(points)), torch.tensor([0, len(points)]), labels)


@pytest.mark.parametrize("variant", list(PARAMS))
def test_parameter_count(variant: str) -> None:
    exact, target = PARAMS[variant]
    count = count_parameters(create_model("spvcnn", variant, num_classes=19))
    assert count == exact
    assert math.isclose(count, target, rel_tol=0.01)


def test_family_and_state_dict_names() -> None:
    family = get_family("spvcnn")
    assert family.variant_names() == ["w16", "w20", "w32"] and family.representation == "voxel"
    state = create_model("spvcnn", "w32", num_classes=19).state_dict()
    assert state["point_transforms.0.0.weight"].shape == (256, 32)
    assert state["point_transforms.1.0.weight"].shape == (128, 256)
    assert state["point_transforms.2.0.weight"].shape == (96, 128)
    assert state["head.weight"].shape == (19, 96)
    assert state["backbone.stem.0.conv.weight"].shape == (27, 4, 32)  # the MinkUNet-18 voxel branch
    with pytest.raises(ConfigError, match="unknown SPVCNN option"):
        create_model("spvcnn", "w16", num_classes=19, grid_size=[1, 2, 3])


def test_trilinear_voxel_to_point_reproduces_a_linear_field() -> None:
    # a full 4x4x4 block of voxels whose feature is a linear function of the voxel centre
    g = torch.stack(torch.meshgrid(*[torch.arange(4)] * 3, indexing="ij"), dim=-1).reshape(-1, 3)
    size = 0.5
    xyz = (g.double() + 0.5) * size  # one point per voxel centre, so voxel (0,0,0) is the grid minimum
    rng = torch.Generator().manual_seed(0)
    probe = 0.25 + torch.rand(50, 3, generator=rng, dtype=torch.float64) * 1.5  # between the outer centres
    pts = torch.cat([xyz, probe])
    vox = voxelize(pts, size)
    centres = (vox.coords[:, 1:].double() + 0.5) * size

    def field(p: torch.Tensor) -> torch.Tensor:
        return torch.stack([1.0 + 2.0 * p[:, 0] - p[:, 1] + 0.5 * p[:, 2], p[:, 2] - 3.0 * p[:, 0]], dim=1)

    x = backend.sparse_tensor(vox.coords, field(centres))
    ctx = PointContext(pts, torch.zeros(len(pts), dtype=torch.int64), vox)
    out = voxel_to_point(x, ctx)
    assert torch.allclose(out, field(pts), atol=1e-9)  # trilinear interpolation is exact on linear fields
    # at stride 2 the sample points are the centres of the 2x2x2 blocks
    coarse_coords = torch.unique(torch.cat([vox.coords[:, :1], vox.coords[:, 1:] // 2], 1), dim=0)
    xc = backend.sparse_tensor(coarse_coords, field((coarse_coords[:, 1:].double() + 0.5) * 2 * size), stride=(2, 2, 2))
    inner = ((pts > 2 * size * 0.5) & (pts < 2 * size * 1.5)).all(1)  # between the coarse centres
    assert torch.allclose(voxel_to_point(xc, ctx)[inner], field(pts[inner]), atol=1e-9)


def test_scatter_mean_point_to_voxel_on_a_tiny_case() -> None:
    pts = torch.tensor([[0.1, 0.1, 0.1], [0.4, 0.2, 0.3], [1.2, 0.1, 0.1], [1.7, 1.9, 0.2]], dtype=torch.float64)
    vox = voxelize(pts, 1.0)  # voxels (0,0,0) ×2, (1,0,0), (1,1,0)
    ctx = PointContext(pts, torch.zeros(4, dtype=torch.int64), vox)
    feats = torch.tensor([[1.0, 10.0], [3.0, 20.0], [5.0, 0.0], [7.0, -1.0]], dtype=torch.float64)
    x = backend.sparse_tensor(vox.coords, torch.zeros(3, 2, dtype=torch.float64))
    fused = point_to_voxel(x, feats, ctx)
    assert fused.feats.tolist() == [[2.0, 15.0], [5.0, 0.0], [7.0, -1.0]]
    # at stride 2 every point falls into the single coarse voxel
    xc = backend.sparse_tensor(torch.zeros(1, 4, dtype=torch.int32), torch.zeros(1, 2, dtype=torch.float64), (2, 2, 2))
    assert point_to_voxel(xc, feats, ctx).feats.tolist() == [[4.0, 7.25]]


def _preset_model(variant: str, **override: object) -> SPVCNN:
    cfg = resolve(f"spvcnn-{variant}-semantickitti").config
    options = {"voxel_size": cfg.dataset.voxel_size, "max_voxels": cfg.dataset.max_voxels, **cfg.model.options}
    model = create_model(cfg.model.family, cfg.model.variant, num_classes=19, **{**options, **override})
    assert isinstance(model, SPVCNN)
    return model


def test_preset_forward_backward_on_a_real_scan() -> None:
    torch.manual_seed(0)
    model = _preset_model("w16", voxel_size=0.25)
    assert model.max_voxels == 80_000
    batch = real_batch(0, every=8)
    logits = model(batch, backend)
    assert logits.shape == (batch.points.shape[0], 19) and bool(torch.isfinite(logits).all())
    logits.square().mean().backward()
    grads = {n: p.grad for n, p in model.named_parameters()}
    assert all(g is not None and bool(torch.isfinite(g).all()) for g in grads.values())
    for name in ("point_transforms.0.0.weight", "point_transforms.1.0.weight", "backbone.encoder.3.down.conv.weight"):
        assert float(grads[name].abs().sum()) > 0, name
    model.eval()
    with torch.no_grad():
        assert torch.equal(model(batch), model(batch))  # deterministic in eval (no dropout)


def test_training_cap_and_short_training_lowers_the_loss() -> None:
    torch.manual_seed(0)
    model = _preset_model("w16", voxel_size=0.5, max_voxels=1500)
    batch = real_batch(1, every=16)
    logits, point_index = model.forward_train(batch)
    assert logits.shape[0] == point_index.shape[0] < batch.points.shape[0]
    optimizer = torch.optim.AdamW(model.parameters(), lr=0.01, weight_decay=0.01, eps=1e-6)
    losses = []
    for _ in range(5):
        optimizer.zero_grad()
        loss = model.training_loss(batch)
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.8 * losses[0], losses
