"""PolarNet: circular padding along φ, point-logit gathering, preset build, training, ONNX export."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from test_spvcnn import real_batch

from lidarseg_cli.config.presets import resolve
from lidarseg_cli.errors import ConfigError
from lidarseg_cli.models import count_parameters, create_model, get_family
from lidarseg_cli.models.polarnet import CircularConv2d, PolarNet, circular_pad
from lidarseg_cli.transforms.grids import POLARNET_GRID


def _preset_model(**override: object) -> PolarNet:
    cfg = resolve("polarnet-semantickitti").config
    assert get_family(cfg.model.family).representation == "bev"
    model = create_model(cfg.model.family, cfg.model.variant, num_classes=19, **{**cfg.model.options, **override})
    assert isinstance(model, PolarNet)
    return model


def test_preset_builds_the_reference_grid_and_head() -> None:
    model = _preset_model()
    assert model.grid == POLARNET_GRID
    assert model.unet.outc.out_channels == 19 * 32  # classes × height bins
    assert model.encoder.mlp[-1].out_features == 512 and model.encoder.compress[0].out_features == 32
    widths = [model.unet.inc[0].out_channels] + [d[1][0].out_channels for d in model.unet.downs]
    assert widths == [64, 128, 256, 512, 512]
    assert model.unet.dropout.p == 0.5
    assert count_parameters(model) == 13_642_450
    with pytest.raises(ConfigError, match="unknown PolarNet option"):
        _preset_model(voxel_size=0.05)


def test_circular_padding_wraps_around_phi() -> None:
    x = torch.arange(2 * 3 * 5, dtype=torch.float64).view(1, 2, 3, 5)
    padded = circular_pad(x, 1)
    assert torch.equal(padded[..., 0], x[..., -1]) and torch.equal(padded[..., -1], x[..., 0])
    assert torch.equal(padded[..., 1:-1], x)
    conv = CircularConv2d(2, 4).double()
    y = conv(x)
    assert y.shape == (1, 4, 3, 5)
    # equals a plain conv on the wrapped input: circular along W (φ), zeros along H (ρ)
    ref = F.conv2d(F.pad(x, (1, 1, 0, 0), mode="circular"), conv.weight, conv.bias, padding=(1, 0))
    assert torch.allclose(y, ref)
    # rolling the input along φ rolls the output the same way (true only with wrap-around padding)
    assert torch.allclose(conv(torch.roll(x, 2, dims=3)), torch.roll(y, 2, dims=3))
    # the first column sees the last one: changing column −1 changes output column 0
    x2 = x.clone()
    x2[..., -1] += 1.0
    assert not torch.allclose(conv(x2)[..., 0], y[..., 0])
    zero_padded = torch.nn.Conv2d(2, 4, 3, padding=1).double()
    zero_padded.load_state_dict(conv.state_dict())
    assert torch.allclose(zero_padded(x2)[..., 0], zero_padded(x)[..., 0])


def test_forward_backward_on_a_real_scan_gathers_cell_and_height_bin() -> None:
    torch.manual_seed(0)
    model = _preset_model(grid_size=[64, 48, 8])
    batch = real_batch(0, every=8)
    logits = model(batch)
    assert logits.shape == (batch.points.shape[0], 19) and bool(torch.isfinite(logits).all())
    logits.square().mean().backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and bool(torch.isfinite(p.grad).all()), name
    model.eval()
    with torch.no_grad():
        feats, bev, height = model.project(batch)
        image = model.bev_features(feats, bev, 1)
        dense = model.unet(image).view(1, 8, 19, 64, 48)  # channel = h · classes + c
        rho, phi = bev // 48, bev % 48
        expected = dense[0, height, :, rho, phi]
        assert torch.allclose(model(batch), expected, atol=1e-5)
        assert int((image.abs().sum(1) > 0).sum()) == int(torch.unique(bev).numel())  # empty cells stay 0


def test_short_training_lowers_the_loss() -> None:
    torch.manual_seed(0)
    model = _preset_model(grid_size=[64, 48, 8])
    batch = real_batch(1, every=8)
    optimizer = torch.optim.AdamW(model.parameters(), lr=0.003, weight_decay=0.01, eps=1e-6)
    losses = []
    for _ in range(4):
        optimizer.zero_grad()
        loss = model.training_loss(batch)
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.85 * losses[0], losses


def test_onnx_export_matches_pytorch(tmp_path: object) -> None:
    pytest.importorskip("onnxruntime")
    from lidarseg_cli.export.onnx import check_onnx, run_onnx

    torch.manual_seed(0)
    model = _preset_model(grid_size=[64, 48, 8]).eval()
    batch = real_batch(0, every=4)
    path = tmp_path / "polarnet.onnx"  # type: ignore[operator]
    assert check_onnx(model, batch, path) < 1e-4
    with torch.no_grad():
        reference = model(batch)
        assert torch.allclose(model.export_module()(*model.export_inputs(batch)), reference, atol=1e-5)
    # the point axis is dynamic: the same file gives the same logits on another scan (other N)
    other = real_batch(2, every=5)
    out = run_onnx(path, model.export_inputs(other))[0]
    with torch.no_grad():
        assert abs(out - model(other).numpy()).max() < 1e-4
