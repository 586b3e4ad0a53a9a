"""Every built-in family, exported with random weights and non-trivial BatchNorm statistics, against
PyTorch on a real SemanticKITTI scan (every 4th point of scan 000000, to keep the suite fast): numpy
preprocessing + onnxruntime must give the logits of ``model(batch)`` to 1e-4 relative error and the
same argmax on >= 99.9 % of the points (fp32). Small voxel grids keep the sparse graphs quick to trace, and
Cylinder3D's U-Net is built at base width 8 instead of 32 (widths 8..128, the same blocks, strides and
graph): the export mechanics and the parity do not depend on the channel count, and the full-width model
made a 225 MB file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from helpers import kitti_scan

from lidarseg_cli.data.batch import collate
from lidarseg_cli.export.onnx import compare_onnx, export_onnx
from lidarseg_cli.models import create_model
from lidarseg_cli.models.cylinder3d import Cylinder3D, Cylinder3DOptions

FAMILIES = {
    "minkunet": ("18-w16", {"voxel_size": 0.4}),
    "spvcnn": ("w16", {"voxel_size": 0.4}),
    "cylinder3d": ("base", {"grid_size": (120, 90, 16)}),
    "polarnet": ("base", {"grid_size": (120, 90, 8)}),
    "cenet": ("resnet34", {"width": 512}),
    "frnet": ("resnet34", {"width": 256}),
}
NARROW = {"cylinder3d": 8}
"""Families built at a narrower base width than their variant's (the family's class, its options parsed as
the variant's builder parses them)."""


def _model(family: str) -> torch.nn.Module:
    variant, options = FAMILIES[family]
    if family == "cylinder3d":  # ``cylinder3d()`` less the width: base 8 instead of 32
        kwargs = Cylinder3DOptions.parse(options).kwargs(exclude={"voxel_size", "grid_align"})
        return Cylinder3D(19, base=NARROW[family], **kwargs)
    return create_model(family, variant, num_classes=19, **options)


def _randomise_bn(model: torch.nn.Module) -> None:
    g = torch.Generator().manual_seed(0)
    for m in model.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.running_mean.copy_(torch.randn(m.running_mean.shape, generator=g) * 0.1)
            m.running_var.copy_(torch.rand(m.running_var.shape, generator=g) + 0.5)


@pytest.mark.parametrize("family", list(FAMILIES))
def test_family_matches_pytorch_on_a_real_scan(family: str, tmp_path: Path) -> None:
    torch.manual_seed(0)
    model = _model(family).eval()
    _randomise_bn(model)
    points = np.fromfile(kitti_scan(0), dtype=np.float32).reshape(-1, 4)[::4]
    path = export_onnx(model, collate([{"points": points}]), tmp_path / f"{family}.onnx", metadata={"k": "v"})
    result = compare_onnx(model, points, path)
    assert result.points == points.shape[0]
    assert result.max_rel <= 1e-4, result
    assert result.agreement >= 0.999, result
    proto = onnx.load(str(path))
    meta = {p.key: p.value for p in proto.metadata_props}
    assert meta["lidarseg.outputs"] == "point_logits" and meta["k"] == "v"
    if family in ("minkunet", "spvcnn", "cylinder3d"):  # the convolutions are in the graph, the maps are inputs
        ops = {n.op_type for n in proto.graph.node}
        assert {"ScatterND", "MatMul", "Gather"} <= ops
        assert any(i.name.endswith("_offsets") for i in proto.graph.input)
    # the same file on another scan (other sizes everywhere)
    other = np.fromfile(kitti_scan(1), dtype=np.float32).reshape(-1, 4)[::7]
    again = compare_onnx(model, other, path)
    assert again.max_rel <= 1e-4 and again.agreement >= 0.999, again
