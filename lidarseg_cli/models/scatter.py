"""Segment reductions over a point axis (``torch.Tensor.scatter_reduce``), autograd-friendly.

Every function takes ``src [N, ...]`` and an ``index [N]`` (int64, values in ``[0, num_segments)``)
and returns ``[num_segments, ...]``; segments that receive no element are 0.

While ``torch.onnx.export`` traces (``torch.onnx.is_in_onnx_export()``) the same results are computed
with ``include_self=True`` formulations (identity-initialised outputs, −∞ → 0 for the maximum), which
export to ONNX ``ScatterElements`` (add / max reductions, opset ≥ 18); ``include_self=False`` does not.
"""

from __future__ import annotations

import torch

__all__ = ["scatter_max", "scatter_mean", "scatter_sum", "segment_counts"]


def _expand(index: torch.Tensor, src: torch.Tensor) -> torch.Tensor:
    if index.dim() != 1 or index.shape[0] != src.shape[0]:
        raise ValueError(f"index must be [N] with N = src.shape[0]; got {tuple(index.shape)} for {tuple(src.shape)}")
    index = index.to(torch.int64)
    return index.view(-1, *([1] * (src.dim() - 1))).expand_as(src)


def _out(src: torch.Tensor, num_segments: int) -> torch.Tensor:
    return src.new_zeros((num_segments, *src.shape[1:]))


def _exporting() -> bool:
    return bool(torch.onnx.is_in_onnx_export())


def scatter_sum(src: torch.Tensor, index: torch.Tensor, num_segments: int) -> torch.Tensor:
    """Per-segment sum of the rows of ``src``."""
    include_self = _exporting()  # adding into zeros: the same result
    return _out(src, num_segments).scatter_reduce(0, _expand(index, src), src, reduce="sum", include_self=include_self)


def segment_counts(index: torch.Tensor, num_segments: int, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Number of elements per segment, ``[num_segments]``."""
    if _exporting():
        ones = torch.ones(index.shape, dtype=dtype, device=index.device)
        return scatter_sum(ones, index, num_segments)
    return torch.bincount(index.to(torch.int64), minlength=num_segments)[:num_segments].to(dtype)


def scatter_mean(src: torch.Tensor, index: torch.Tensor, num_segments: int) -> torch.Tensor:
    """Per-segment mean of the rows of ``src`` (0 for an empty segment)."""
    total = scatter_sum(src, index, num_segments)
    count = segment_counts(index, num_segments, dtype=src.dtype).clamp_min(1)
    return total / count.view(-1, *([1] * (src.dim() - 1)))


def scatter_max(src: torch.Tensor, index: torch.Tensor, num_segments: int) -> torch.Tensor:
    """Per-segment element-wise maximum of the rows of ``src`` (0 for an empty segment).

    The gradient flows to the arg-max element(s) of each segment (split evenly between ties).
    """
    if _exporting():
        lowest = torch.full((num_segments, *src.shape[1:]), float("-inf"), dtype=src.dtype, device=src.device)
        out = lowest.scatter_reduce(0, _expand(index, src), src, reduce="amax", include_self=True)
        return torch.where(out == float("-inf"), torch.zeros_like(out), out)
    return _out(src, num_segments).scatter_reduce(0, _expand(index, src), src, reduce="amax", include_self=False)
