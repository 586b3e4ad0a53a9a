"""CENet: parameter count, preset build, forward / backward on a real scan, a short training run."""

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
from lidarseg_cli.models.cenet import CENet
from lidarseg_cli.models.knn import knn_labels

SCANS = require_test_data(KITTI_SEQ)
PARAMS = 6_781_452  # SPEC §2: ≈ 6.8 M


@cache
def _sample(i: int) -> dict[str, np.ndarray]:
    points = np.fromfile(SCANS / "velodyne" / f"{i:06d}.bin", dtype=np.float32).reshape(-1, 4)
    raw = np.fromfile(SCANS / "labels" / f"{i:06d}.label", dtype=np.uint32) & 0xFFFF
    return {"points": points, "labels": INFO.raw_to_train[raw].astype(np.int64)}


def _batch(*scans: int) -> PointBatch:
    return collate([_sample(i) for i in scans])


def _preset_model(**override: object) -> CENet:
    cfg = resolve("cenet-semantickitti").config.model
    model = create_model(cfg.family, cfg.variant, num_classes=19, **{**cfg.options, **override})
    assert isinstance(model, CENet)
    return model


def test_parameter_count_and_preset() -> None:
    model = _preset_model()
    assert (model.height, model.width, model.fov_up, model.fov_down) == (64, 2048, 3.0, -25.0)
    assert model.knn and model.knn_params == {"k": 7, "search": 7, "sigma": 1.0, "cutoff": 2.0}
    n = count_parameters(model)
    assert n == PARAMS and abs(n - 6.8e6) / 6.8e6 < 0.01
    assert count_parameters(create_model("cenet", "resnet34", num_classes=19, width=512)) == PARAMS
    assert "cenet/resnet34" in list_models("cenet")


@pytest.mark.parametrize(
    "options",
    [{"width": 1000}, {"height": 60}, {"fov_up": -30.0}, {"knn_search": 6}, {"colour": 1}, {"loss_weights": [1.0]}],
)
def test_bad_options_are_config_errors(options: dict[str, object]) -> None:
    with pytest.raises(ConfigError):
        create_model("cenet", "resnet34", num_classes=19, **options)


def test_forward_real_scan_every_point_and_knn() -> None:
    torch.manual_seed(0)
    model = _preset_model(width=512).eval()
    batch = _batch(0)
    n = batch.points.shape[0]
    with torch.no_grad():
        scores = model(batch)
        rb = model.project(batch)
        logits = model.net(rb.image)
    assert scores.shape == (n, 19) and torch.isfinite(scores).all()
    # eval scores are KNN votes: their argmax is the KNN label of the pixel predictions
    expected = knn_labels(rb.proj_range, logits.argmax(1), rb.depth, rb.point_batch, rb.py, rb.px, 19)
    assert torch.equal(scores.argmax(1), expected)
    assert torch.allclose(scores.exp().sum(1), torch.ones(n), atol=1e-4)
    # without KNN (and in training mode) a point gets its pixel's logits
    model.knn = False
    with torch.no_grad():
        plain = model(batch)
    assert torch.allclose(plain, logits[0, :, rb.py, rb.px].T)
    assert rb.label_image is not None and rb.label_image.shape == (1, 64, 512)


def test_training_on_real_scans_lowers_the_loss() -> None:
    torch.manual_seed(0)
    model = create_model("cenet", "resnet34", num_classes=19, width=512, height=8)
    batch = _batch(0, 1)  # two full real scans, squeezed into 8-row images to keep the CPU test short
    model.train()
    optimiser = torch.optim.AdamW(model.parameters(), lr=2e-3, weight_decay=0.01, eps=1e-6)
    losses = []
    for _ in range(3):
        optimiser.zero_grad()
        loss = model.training_loss(batch)  # main + 3 aux heads, CE + 1.5 Lovász + boundary each
        loss.backward()
        assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
        optimiser.step()
        losses.append(loss.item())
    assert model.net.head.weight.grad is not None and model.net.aux_heads[2].weight.grad is not None
    assert losses[0] < 4 * (1.0 + 1.5 + 1.0) * 3  # four heads, each bounded by CE(≈ln 19)+1.5+1
    assert losses[-1] < losses[0] - 0.2, losses
    assert model(batch).shape == (batch.points.shape[0], 19)
