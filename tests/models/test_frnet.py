"""FRNet: parameter count, preset build, forward on a real scan, a short training run."""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest
import torch
from helpers import KITTI_SEQ, require_test_data

from lidarseg_cli.config.presets import resolve
from lidarseg_cli.data.batch import PointBatch, collate
from lidarseg_cli.datasets.semantickitti import INFO
from lidarseg_cli.errors import ConfigError
from lidarseg_cli.models import count_parameters, create_model, list_models
from lidarseg_cli.models.frnet import FRNet
from lidarseg_cli.models.scatter import scatter_max
from lidarseg_cli.transforms.projection import frustum_index

SCANS = require_test_data(KITTI_SEQ)
PARAMS = 10_028_991  # SPEC §2: ≈ 10.0 M


@cache
def _sample(i: int) -> dict[str, np.ndarray]:
    points = np.fromfile(SCANS / "velodyne" / f"{i:06d}.bin", dtype=np.float32).reshape(-1, 4)
    raw = np.fromfile(SCANS / "labels" / f"{i:06d}.label", dtype=np.uint32) & 0xFFFF
    return {"points": points, "labels": INFO.raw_to_train[raw].astype(np.int64)}


def _batch(*scans: int, step: int = 1) -> PointBatch:
    return collate([{k: v[::step] for k, v in _sample(i).items()} for i in scans])


def test_parameter_count_and_preset() -> None:
    cfg = resolve("frnet-semantickitti").config.model
    model = create_model(cfg.family, cfg.variant, num_classes=19, **cfg.options)
    assert isinstance(model, FRNet)
    assert (model.height, model.width, model.fov_up, model.fov_down) == (64, 512, 3.0, -25.0)
    n = count_parameters(model)
    assert n == PARAMS and abs(n - 10.0e6) / 10.0e6 < 0.01
    nusc = create_model("frnet", "resnet34", num_classes=16, height=32, width=480, fov_up=10.0, fov_down=-30.0)
    assert count_parameters(nusc) == PARAMS - 4 * (128 * 3 + 3) - (64 * 3 + 3)  # 16 classes: 3 fewer per head
    assert "frnet/resnet34" in list_models("frnet")


@pytest.mark.parametrize("options", [{"height": 30}, {"fov_down": 5.0}, {"depth": 18}, {"aux_weights": [1, 2]}])
def test_bad_options_are_config_errors(options: dict[str, object]) -> None:
    with pytest.raises(ConfigError):
        create_model("frnet", "resnet34", num_classes=19, **options)


def test_forward_real_scan_at_preset_size() -> None:
    torch.manual_seed(0)
    cfg = resolve("frnet-semantickitti").config.model
    model = create_model(cfg.family, cfg.variant, num_classes=19, **cfg.options).eval()
    batch = _batch(0)
    with torch.no_grad():
        logits = model(batch)
    assert logits.shape == (batch.points.shape[0], 19) and torch.isfinite(logits).all()
    # points of one frustum differ (the point branch keeps per-point detail)
    idx = frustum_index(batch.points[:, :3], 64, 512, 3.0, -25.0)
    crowded = int(torch.bincount(idx).argmax())
    assert logits[idx == crowded].std(0).max() > 0


def test_encoder_pools_per_frustum() -> None:
    model = create_model("frnet", "resnet34", num_classes=19, height=8, width=16).eval()
    pts = torch.tensor([[5.0, 0.0, 0.0, 0.1], [5.2, 0.1, 0.0, 0.3], [-3.0, 1.0, -1.0, 0.2]])
    py, px, pb = model.frustums(PointBatch(pts, torch.tensor([0, 3])))
    index = (pb * 8 + py) * 16 + px
    with torch.no_grad():
        image, feats = model.core.encoder(pts, index, (1, 8, 16))
        pooled = scatter_max(feats[-1], index, 128)
        expected = model.core.encoder.compress(pooled)
    assert image.shape == (1, 16, 8, 16) and [f.shape[1] for f in feats] == [64, 128, 256, 256]
    flat = image.permute(0, 2, 3, 1).reshape(128, 16)
    occupied = torch.zeros(128, dtype=torch.bool)
    occupied[index] = True
    assert torch.allclose(flat[occupied], expected[occupied]) and torch.all(flat[~occupied] == 0)


def test_training_on_real_scans_lowers_the_loss() -> None:
    torch.manual_seed(0)
    model = create_model("frnet", "resnet34", num_classes=19, height=16, width=128)
    batch = _batch(0, 1, step=8)  # every 8th point of two real scans keeps this CPU test short
    model.train()
    optimiser = torch.optim.AdamW(model.parameters(), lr=2e-3, weight_decay=0.01, eps=1e-6)
    losses = []
    for _ in range(3):
        optimiser.zero_grad()
        loss = model.training_loss(batch)  # point CE + 4 aux heads (CE + 1.5 Lovász + boundary)
        loss.backward()
        assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
        optimiser.step()
        losses.append(loss.item())
    assert model.core.head.classifier.weight.grad is not None
    assert all(h.weight.grad is not None for h in model.core.aux_heads)
    assert model.core.encoder.layers[0][0].weight.grad.abs().sum() > 0  # gradients reach the point encoder
    assert losses[-1] < losses[0] - 0.2, losses
