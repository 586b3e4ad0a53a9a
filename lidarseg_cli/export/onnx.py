"""ONNX export of the dense part of range-view / BEV models, and a check against onnxruntime.

A model is exported when its segmentor capabilities declare an
:class:`~lidarseg_cli.models.api.OnnxSpec` (built-ins and plugins alike):

* ``module()`` — the part that runs on fixed-layout dense tensors (for CENet the range-image
  network; for FRNet the whole network on points plus their frustum coordinates);
* ``inputs(batch)`` — that module's inputs for a :class:`PointBatch` (the data-side projection /
  voxelisation stays in Python);
* ``input_names``, ``output_names`` and ``dynamic_axes`` of the graph.

The built-ins implement the spec with ``export_module()`` / ``export_inputs(batch)`` methods, the
:class:`OnnxExportable` protocol. The first output of the exported module is compared by
:func:`check_onnx`. Export uses the TorchScript-based exporter (``dynamo=False``, which needs no
``onnxscript``) at opset 18, the first opset whose ``ScatterElements`` has a ``max`` reduction (used by
FRNet's scatter-max).
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np
import torch
from torch import nn

from lidarseg_cli.data.batch import PointBatch
from lidarseg_cli.models.api import OnnxSpec, capabilities_of

__all__ = ["DEFAULT_OPSET", "OnnxExportable", "check_onnx", "export_onnx", "run_onnx"]

DEFAULT_OPSET = 18


@runtime_checkable
class OnnxExportable(Protocol):
    """The export methods of the built-in exportable models, behind their :class:`OnnxSpec`."""

    def export_module(self) -> nn.Module: ...

    def export_inputs(self, batch: PointBatch) -> tuple[torch.Tensor, ...]: ...


def _spec(model: nn.Module) -> OnnxSpec:
    """The model's declared ONNX spec; a one-line :class:`ConfigError` when it declares none."""
    return capabilities_of(model).require_onnx(type(model).__name__)


def export_onnx(model: nn.Module, batch: PointBatch, path: str | Path, opset: int = DEFAULT_OPSET) -> Path:
    """Export the spec's ``module()`` traced on its ``inputs(batch)`` to ``path`` (eval mode)."""
    spec = _spec(model)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    model.eval()
    with torch.no_grad():
        inputs = spec.inputs(batch)
        module = spec.module()
        axes = {name: dict(dims) for name, dims in spec.dynamic_axes.items()}
        torch.onnx.export(
            module,
            inputs,
            str(path),
            input_names=list(spec.input_names),
            output_names=list(spec.output_names),
            dynamic_axes=axes or None,
            opset_version=opset,
            dynamo=False,
            do_constant_folding=True,
        )
    return path


def run_onnx(path: str | Path, inputs: tuple[torch.Tensor, ...], threads: int | None = None) -> list[np.ndarray]:
    """Run an exported model on CPU with onnxruntime; returns its outputs as numpy arrays."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.log_severity_level = 3  # shape-inference notes on the scatter outputs are not problems
    if threads is not None:
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
    session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    feed = {inp.name: t.detach().cpu().numpy() for inp, t in zip(session.get_inputs(), inputs, strict=True)}
    return session.run(None, feed)


def check_onnx(model: nn.Module, batch: PointBatch, path: str | Path, export: bool = True) -> float:
    """Export (unless ``export=False``) and return ``max |logits_onnxruntime − logits_torch|`` on ``batch``."""
    spec = _spec(model)
    if export:
        export_onnx(model, batch, path)
    model.eval()
    with torch.no_grad():
        inputs = spec.inputs(batch)
        ref = spec.module()(*inputs)
    if isinstance(ref, list | tuple):
        ref = ref[0]
    out = run_onnx(path, inputs)[0]
    if out.shape != tuple(ref.shape):
        raise AssertionError(f"onnx output shape {out.shape} != torch {tuple(ref.shape)}")
    return float(np.abs(out.astype(np.float64) - ref.double().numpy()).max())
