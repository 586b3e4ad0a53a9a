"""Evaluation: per-point predictions of a model and the confusion matrix over a whole split."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterable
from typing import Any

import torch
from torch import nn

from lidarseg_cli.config.schema import EvalConfig
from lidarseg_cli.data.batch import PointBatch
from lidarseg_cli.engine.device import amp_dtype
from lidarseg_cli.metrics.confusion import ConfusionMatrix


def autocast(device: torch.device, enabled: bool) -> contextlib.AbstractContextManager[Any]:
    """bfloat16 autocast on CPU, float16 on CUDA, or nothing."""
    if not enabled:
        return contextlib.nullcontext()
    return torch.autocast(device_type=device.type, dtype=amp_dtype(device))


def forward_logits(model: nn.Module, batch: PointBatch, device: torch.device, amp: bool = False) -> torch.Tensor:
    """Logits ``[N, C']`` for every point of ``batch`` (float32), in eval mode, without gradients."""
    model.eval()
    with torch.inference_mode(), autocast(device, amp):
        logits = model(batch.to(device))
    if logits.ndim != 2 or logits.shape[0] != batch.points.shape[0]:
        raise RuntimeError(
            f"the model returned logits of shape {tuple(logits.shape)} for {batch.points.shape[0]} points"
        )
    return logits.float()


def predict(
    model: nn.Module,
    batch: PointBatch,
    device: torch.device,
    amp: bool = False,
    tta: EvalConfig | None = None,
    stats: dict[str, Any] | None = None,
    *,
    limits: EvalConfig | None = None,
) -> torch.Tensor:
    """Train-id prediction ``[N]`` (int64, on CPU) of every point; may be ``>= C`` for an ignore logit.

    With ``tta`` (the preset's eval section), the per-point softmax is averaged over the test-time
    augmentation views (:func:`lidarseg_cli.augmentations.tta.predict_tta`) before the argmax.

    Without TTA, a model that declares tiling or point chunks in its segmentor capabilities takes
    the memory-bounded path of :mod:`lidarseg_cli.engine.chunking` with the ``max_points`` /
    ``max_voxels`` / ``tile_overlap`` of ``limits`` (an eval section; ``None`` = the schema
    defaults): the same predictions as one plain pass, without its ``[N, C]`` point logits and,
    with ``max_voxels``, in tiles.
    """
    if tta is None:
        from lidarseg_cli.engine.chunking import chunked_predict, supports_chunking

        if not supports_chunking(model):
            return forward_logits(model, batch, device, amp).argmax(dim=1).cpu()
        cfg = limits if limits is not None else EvalConfig()
        model.eval()
        with torch.inference_mode(), autocast(device, amp):
            pred = chunked_predict(
                model,
                batch.to(device),
                max_points=cfg.max_points,
                max_voxels=cfg.max_voxels,
                tile_overlap=cfg.tile_overlap,
            )
        return pred.cpu()
    from lidarseg_cli.augmentations.tta import predict_tta

    model.eval()
    with autocast(device, amp):
        probs = predict_tta(model, batch.to(device), tta, stats=stats)
    return probs.argmax(dim=1).cpu()


def tta_time_multiple(model: nn.Module, batch: PointBatch, device: torch.device, amp: bool, tta: EvalConfig) -> float:
    """How many times longer a TTA prediction of ``batch`` takes than a plain one (measured once)."""
    started = time.perf_counter()
    predict(model, batch, device, amp)
    plain = time.perf_counter() - started
    started = time.perf_counter()
    predict(model, batch, device, amp, tta)
    return (time.perf_counter() - started) / max(plain, 1e-9)


def confusion_over(
    model: nn.Module,
    batches: Iterable[PointBatch],
    *,
    num_classes: int,
    ignore_index: int,
    device: torch.device,
    amp: bool = False,
    on_batch: Callable[[PointBatch, torch.Tensor], None] | None = None,
    tta: EvalConfig | None = None,
    stats: dict[str, Any] | None = None,
    limits: EvalConfig | None = None,
) -> ConfusionMatrix:
    """Accumulate the confusion matrix of ``model`` over all points of ``batches``.

    ``limits`` (an eval section) bounds the memory of each prediction, see :func:`predict`.
    """
    confusion = ConfusionMatrix(num_classes, ignore_index)
    was_training = model.training
    try:
        for batch in batches:
            if batch.labels is None:
                from lidarseg_cli.errors import DataError

                raise DataError("evaluation needs labels, but this split has none", hint="pick a labelled split")
            pred = predict(model, batch, device, amp, tta, stats, limits=limits)
            confusion.update(pred, batch.labels)
            if on_batch is not None:
                on_batch(batch, pred)
    finally:
        model.train(was_training)
    return confusion


def reduce_confusion(confusion: ConfusionMatrix, ctx: Any) -> ConfusionMatrix:
    """The sum of every rank's confusion matrix (each rank scored its shard of the split), in place."""
    if not ctx.enabled:
        return confusion
    from lidarseg_cli.engine.distributed import all_reduce_sum

    total = all_reduce_sum(ctx, torch.from_numpy(confusion.matrix), "while summing the validation confusion")
    confusion.matrix = total.cpu().numpy().astype(confusion.matrix.dtype)
    return confusion
