"""The AdamW every training step uses: the trainer's, and the benchmarks' (so they time what training runs)."""

from __future__ import annotations

from collections.abc import Iterable

import torch

FUSED_DEVICES = ("cpu", "cuda")
"""Devices with torch's fused AdamW kernel (one pass per tensor instead of about ten elementwise ops)."""
FUSED_DTYPES = (torch.float32, torch.float64, torch.float16, torch.bfloat16)


def adamw(
    params: Iterable[torch.nn.Parameter],
    *,
    lr: float,
    betas: tuple[float, float] = (0.9, 0.999),
    eps: float = 1e-8,
    weight_decay: float = 0.01,
) -> torch.optim.AdamW:
    """``torch.optim.AdamW`` with the fused kernel where every parameter allows it.

    The fused step is the same update as the per-tensor loop up to float rounding; on CPU it takes
    about half the time for MinkUNet-34-W32's 37.9M parameters (docs/benchmarks.md).
    """
    params = list(params)
    fused = bool(params) and all(p.device.type in FUSED_DEVICES and p.dtype in FUSED_DTYPES for p in params)
    return torch.optim.AdamW(params, lr=lr, betas=betas, eps=eps, weight_decay=weight_decay, fused=fused or None)
