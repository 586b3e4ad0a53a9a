"""ONNX export of CENet (range-image network) and FRNet (whole network incl. scatter) vs PyTorch."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from helpers import KITTI_SEQ, require_test_data

from lidarseg_cli.data.batch import collate
from lidarseg_cli.errors import ConfigError
from lidarseg_cli.export.onnx import OnnxExportable, check_onnx, export_onnx, run_onnx
from lidarseg_cli.models import create_model

SCANS = require_test_data(KITTI_SEQ)


def _points(i: int) -> np.ndarray:
    return np.fromfile(SCANS / "velodyne" / f"{i:06d}.bin", dtype=np.float32).reshape(-1, 4)


def _randomise_bn(model: torch.nn.Module) -> None:
    """Non-trivial BN statistics, so that the exported eval-mode graph is really exercised."""
    g = torch.Generator().manual_seed(0)
    for m in model.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.running_mean.copy_(torch.randn(m.running_mean.shape, generator=g) * 0.1)
            m.running_var.copy_(torch.rand(m.running_var.shape, generator=g) + 0.5)


def test_cenet_export_matches_pytorch(tmp_path: Path) -> None:
    torch.manual_seed(0)
    model = create_model("cenet", "resnet34", num_classes=19, width=512, height=16)
    _randomise_bn(model)
    batch = collate([{"points": _points(0)}])
    path = tmp_path / "cenet.onnx"
    diff = check_onnx(model, batch, path)
    assert diff < 1e-4, diff
    graph = onnx.load(str(path))
    assert graph.opset_import[0].version >= 17
    assert [i.name for i in graph.graph.input] == ["range_image"]
    # the exported logits give the same point predictions after (PyTorch) KNN post-processing
    model.eval()
    rb = model.project(batch)
    onnx_logits = torch.from_numpy(run_onnx(path, (rb.image,))[0])
    with torch.no_grad():
        assert torch.equal(model.knn_scores(rb, onnx_logits).argmax(1), model(batch).argmax(1))


def test_frnet_export_matches_pytorch_with_dynamic_points(tmp_path: Path) -> None:
    torch.manual_seed(0)
    model = create_model("frnet", "resnet34", num_classes=19, height=16, width=128)
    _randomise_bn(model)
    path = tmp_path / "frnet.onnx"
    diff = check_onnx(model, collate([{"points": _points(0)[::4]}]), path)
    assert diff < 1e-4, diff
    ops = {n.op_type for n in onnx.load(str(path)).graph.node}
    assert "ScatterElements" in ops  # the frustum scatter-max / mean are in the graph, not precomputed
    # the same file on another scan (another number of points)
    other = collate([{"points": _points(1)[::5]}])
    assert check_onnx(model, other, path, export=False) < 1e-4
    with torch.no_grad():
        assert torch.allclose(model.eval()(other), model.export_module()(*model.export_inputs(other)))


def test_non_exportable_model_is_a_config_error(tmp_path: Path) -> None:
    assert isinstance(create_model("cenet", "resnet34", num_classes=19, width=512), OnnxExportable)
    with pytest.raises(ConfigError):
        export_onnx(torch.nn.Linear(2, 2), collate([{"points": _points(0)[:10]}]), tmp_path / "x.onnx")
