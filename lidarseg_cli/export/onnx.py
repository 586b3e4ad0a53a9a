"""ONNX export of the dense part of range-view / BEV models, and a check against onnxruntime.

Protocol (:class:`OnnxExportable`): a model exposes

* ``export_module() -> nn.Module`` — the part that runs on fixed-layout dense tensors (for CENet the
  range-image network; for FRNet the whole network on points plus their frustum coordinates);
* ``export_inputs(batch) -> tuple[Tensor, ...]`` — that module's inputs for a :class:`PointBatch`
  (the data-side projection / voxelisation stays in Python);
* optionally ``export_names() -> (input_names, output_names, dynamic_axes)``.

The first output of the exported module is compared by :func:`check_onnx`. Export uses the
TorchScript-based exporter (``dynamo=False``, which needs no ``onnxscript``) at opset 18, the first
opset whose ``ScatterElements`` has a ``max`` reduction (used by FRNet's scatter-max).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch
from torch import nn

from lidarseg_cli.data.batch import PointBatch
from lidarseg_cli.errors import ConfigError

__all__ = ["DEFAULT_OPSET", "OnnxExportable", "check_onnx", "export_onnx", "run_onnx"]

DEFAULT_OPSET = 18


@runtime_checkable
class OnnxExportable(Protocol):
    """What a model implements to be exported (see the module docstring)."""

    def export_module(self) -> nn.Module: ...

    def export_inputs(self, batch: PointBatch) -> tuple[torch.Tensor, ...]: ...


def _names(model: Any, inputs: tuple[torch.Tensor, ...]) -> tuple[list[str], list[str], dict[str, dict[int, str]]]:
    if hasattr(model, "export_names"):
        ins, outs, axes = model.export_names()
        return list(ins), list(outs), dict(axes)
    return [f"input_{i}" for i in range(len(inputs))], ["logits"], {}


def _require(model: Any) -> None:
    if not isinstance(model, OnnxExportable):
        raise ConfigError(
            f"{type(model).__name__} cannot be exported to ONNX",
            hint="the model needs export_module() and export_inputs(batch) (range-view and BEV models)",
        )


def export_onnx(model: nn.Module, batch: PointBatch, path: str | Path, opset: int = DEFAULT_OPSET) -> Path:
    """Export ``model.export_module()`` traced on ``model.export_inputs(batch)`` to ``path`` (eval mode)."""
    _require(model)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    model.eval()
    with torch.no_grad():
        inputs = model.export_inputs(batch)  # type: ignore[attr-defined]
        module = model.export_module()  # type: ignore[attr-defined]
        input_names, output_names, axes = _names(model, inputs)
        torch.onnx.export(
            module,
            inputs,
            str(path),
            input_names=input_names,
            output_names=output_names,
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
    _require(model)
    if export:
        export_onnx(model, batch, path)
    model.eval()
    with torch.no_grad():
        inputs = model.export_inputs(batch)  # type: ignore[attr-defined]
        ref = model.export_module()(*inputs)  # type: ignore[attr-defined]
    if isinstance(ref, list | tuple):
        ref = ref[0]
    out = run_onnx(path, inputs)[0]
    if out.shape != tuple(ref.shape):
        raise AssertionError(f"onnx output shape {out.shape} != torch {tuple(ref.shape)}")
    return float(np.abs(out.astype(np.float64) - ref.double().numpy()).max())
