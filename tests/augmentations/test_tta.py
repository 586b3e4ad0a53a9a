"""Test-time augmentation: the view grid, exact softmax averaging, batching, and real model families."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from lidarseg_cli.augmentations.tta import View, predict_tta, stack_views, tta_views
from lidarseg_cli.config.schema import EvalConfig
from lidarseg_cli.data.batch import PointBatch, collate


class PositionModel(torch.nn.Module):
    """Logits that depend on the absolute point position (so every view differs)."""

    def __init__(self) -> None:
        super().__init__()
        self.lin = torch.nn.Linear(4, 5)
        self.calls = 0

    def forward(self, batch: PointBatch) -> torch.Tensor:
        self.calls += 1
        return self.lin(torch.sin(batch.points[:, :4] * 0.7)) * 3


def small_batch(scans, n: int = 400) -> PointBatch:
    return collate([{"points": s.points[:: s.points.shape[0] // n][:n]} for s in scans[:2]])


def test_view_grid_matches_the_report() -> None:
    assert len(tta_views(EvalConfig())) == 36
    assert len(tta_views(EvalConfig(tta_rotations=[], tta_scales=[]))) == 4
    assert len(tta_views(EvalConfig(tta_scales=[]))) == 12
    assert len(tta_views(EvalConfig(tta_translations=[(0, 0, 0), (0.1, 0, 0), (0, 0.1, 0)]))) == 108
    assert View().is_identity and sum(v.is_identity for v in tta_views(EvalConfig())) == 1


def test_view_transform() -> None:
    p = torch.tensor([[1.0, 2.0, 3.0, 0.5]])
    out = View("x", math.pi / 2, 2.0, (0.1, 0.2, 0.3)).apply(p)
    # flip x: (-1, 2); rotate 90°: (-2, -1); scale 2: (-4, -2), z 6; translate
    torch.testing.assert_close(out, torch.tensor([[-3.9, -1.8, 6.3, 0.5]]))


def test_stack_views_offsets(scans) -> None:
    batch = small_batch(scans)
    views = tta_views(EvalConfig(tta_rotations=[0.0], tta_scales=[1.0]))
    stacked = stack_views(batch, views)
    n = int(batch.offsets[-1])
    assert stacked.batch_size == 4 * batch.batch_size and int(stacked.offsets[-1]) == 4 * n
    torch.testing.assert_close(stacked.points[n : 2 * n, 0], -batch.points[:, 0])


def test_merge_is_exactly_the_mean_of_view_softmaxes(scans) -> None:
    torch.manual_seed(0)
    model = PositionModel().eval()
    batch = small_batch(scans)
    cfg = EvalConfig()
    views = tta_views(cfg)
    with torch.no_grad():
        per_view = [torch.softmax(model(stack_views(batch, [v])), dim=1) for v in views]
    expected = torch.stack(per_view).mean(dim=0)
    stats: dict = {}
    model.calls = 0
    merged = predict_tta(model, batch, cfg, batch_views=8, stats=stats)
    torch.testing.assert_close(merged, expected, rtol=0, atol=2e-7)
    assert stats["num_views"] == 36 and stats["forwards"] == 5 and model.calls == 5
    torch.testing.assert_close(predict_tta(model, batch, cfg, batch_views=1), merged, rtol=0, atol=2e-7)
    assert merged.shape == (int(batch.offsets[-1]), 5)
    torch.testing.assert_close(merged.sum(dim=1), torch.ones(merged.shape[0]))
    # the views really differ
    assert min((per_view[0] - p).abs().max().item() for p in per_view[1:]) > 1e-4


@pytest.mark.parametrize(
    ("family", "variant", "options"), [("minkunet", "18-w16", {}), ("cenet", "resnet34", {"width": 512})]
)
def test_real_families_see_different_views(scans, family, variant, options) -> None:
    from lidarseg_cli.models import create_model

    torch.manual_seed(0)
    model = create_model(family, variant, num_classes=19, **options).eval()
    batch = collate([{"points": scans[0].points[::400]}])
    n = int(batch.offsets[-1])
    cfg = EvalConfig(tta_flips=["none", "xy"], tta_rotations=[0.0], tta_scales=[1.0])
    with torch.no_grad():  # both views as two scans of one forward (what predict_tta does)
        logits = model(stack_views(batch, tta_views(cfg)))
    assert logits.shape == (2 * n, 19)
    assert (logits[:n] - logits[n:]).abs().max() > 1e-4, "the second view did not change the model's input"
    if family == "minkunet":  # views one at a time give the same merge as the stacked forward
        with torch.no_grad():
            single = [torch.softmax(model(stack_views(batch, [v])), 1) for v in tta_views(cfg)]
        merged = predict_tta(model, batch, cfg, batch_views=2)
        torch.testing.assert_close(merged, (single[0] + single[1]) / 2, rtol=1e-4, atol=1e-4)


def test_bad_batch_views(scans) -> None:
    with pytest.raises(ValueError):
        predict_tta(PositionModel(), small_batch(scans), EvalConfig(), batch_views=0)
    assert np.isfinite(predict_tta(PositionModel(), small_batch(scans), EvalConfig(tta_flips=[])).numpy()).all()
