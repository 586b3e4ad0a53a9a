"""Gather → GEMM per kernel offset → scatter-add, with a hand-written backward.

Forward: ``Y = X[centre-identity] @ W_c + scatter_out(Σ_k X[in_k] @ W_k)``.
Backward: ``dX = dY @ W_cᵀ + scatter_in(Σ_k dY[out_k] @ W_kᵀ)``, ``dW_k = X[in_k]ᵀ @ dY[out_k]``.
All pairs of a map are gathered in one ``index_select`` into a reused workspace, multiplied offset
by offset into a second workspace with ``torch.mm(..., out=...)`` and scattered with one
``index_add_``; the workspaces persist across calls so large buffers are not page-faulted in again
for every layer (SPEC §8). In deterministic mode the scatter runs segment by segment: indices are
unique within a segment, so no two writes to a row ever race, on CPU or CUDA.
"""

from __future__ import annotations

from typing import Any

import torch

from lidarseg_cli.backends.native.kernel_map import KernelMap


class Workspace:
    """Grow-only scratch buffers keyed by (slot, dtype, device); views are handed out, never kept."""

    def __init__(self) -> None:
        self._buffers: dict[tuple[str, torch.dtype, torch.device], torch.Tensor] = {}

    def get(self, slot: str, rows: int, cols: int, like: torch.Tensor) -> torch.Tensor:
        need = rows * cols
        key = (slot, like.dtype, like.device)
        buf = self._buffers.get(key)
        if buf is None or buf.numel() < need:
            buf = torch.empty(need + need // 4 + 1024, dtype=like.dtype, device=like.device)
            self._buffers[key] = buf
        return buf[:need].view(rows, cols)

    def clear(self) -> None:
        """Free every buffer (e.g. after a benchmark or before a memory-heavy phase)."""
        self._buffers.clear()

    @property
    def nbytes(self) -> int:
        return sum(b.numel() * b.element_size() for b in self._buffers.values())


WORKSPACE = Workspace()


def _scatter(out: torch.Tensor, index: torch.Tensor, src: torch.Tensor, km: KernelMap, deterministic: bool) -> None:
    if deterministic:
        for _, start, count in km.segments:
            out.index_add_(0, index[start : start + count], src[start : start + count])
    else:
        out.index_add_(0, index, src)


def conv_forward(feats: torch.Tensor, weight: torch.Tensor, km: KernelMap, deterministic: bool) -> torch.Tensor:
    """``Y [n_out, C_out]`` of the map ``km`` with canonical weight ``[K, C_in, C_out]`` (no autograd)."""
    cin, cout = int(weight.shape[1]), int(weight.shape[2])
    centre = km.centre
    out = torch.mm(feats, weight[centre]) if centre is not None else feats.new_zeros(km.n_out, cout)
    pairs = int(km.in_idx.numel())
    if pairs:
        gathered = WORKSPACE.get("fwd_in", pairs, cin, feats)
        torch.index_select(feats, 0, km.in_idx, out=gathered)
        prod = WORKSPACE.get("fwd_out", pairs, cout, feats)
        for k, start, count in km.segments:
            torch.mm(gathered[start : start + count], weight[k], out=prod[start : start + count])
        _scatter(out, km.out_idx, prod, km, deterministic)
    return out


def conv_backward(
    grad: torch.Tensor,
    feats: torch.Tensor,
    weight: torch.Tensor,
    km: KernelMap,
    deterministic: bool,
    need_x: bool,
    need_w: bool,
) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """Gradients ``(dX, dW)`` of :func:`conv_forward`; skipped ones are ``None``."""
    cin = int(weight.shape[1])
    grad = grad.contiguous()
    dx = dw = None
    if need_x:
        centre = km.centre
        dx = torch.mm(grad, weight[centre].t()) if centre is not None else feats.new_zeros(km.n_in, cin)
    if need_w:
        dw = torch.zeros_like(weight)
        if km.centre is not None:
            torch.mm(feats.t(), grad, out=dw[km.centre])
    pairs = int(km.in_idx.numel())
    if pairs and (need_x or need_w):
        g_out = WORKSPACE.get("bwd_out", pairs, int(weight.shape[2]), grad)
        torch.index_select(grad, 0, km.out_idx, out=g_out)
        g_in = WORKSPACE.get("bwd_in", pairs, cin, grad)
        if need_w:
            torch.index_select(feats, 0, km.in_idx, out=g_in)
        for k, start, count in km.segments:
            rows = slice(start, start + count)
            if dw is not None:
                torch.mm(g_in[rows].t(), g_out[rows], out=dw[k])
            if need_x:  # overwrite the gathered inputs of this segment, no longer needed
                torch.mm(g_out[rows], weight[k].t(), out=g_in[rows])
        if dx is not None:
            _scatter(dx, km.in_idx, g_in, km, deterministic)
    return dx, dw


class SparseConvFunction(torch.autograd.Function):
    """Autograd wrapper of :func:`conv_forward` / :func:`conv_backward` (first order only)."""

    @staticmethod
    def forward(  # type: ignore[override]
        ctx: Any, feats: torch.Tensor, weight: torch.Tensor, km: KernelMap, deterministic: bool
    ) -> torch.Tensor:
        ctx.km = km
        ctx.deterministic = deterministic
        ctx.save_for_backward(feats, weight)
        return conv_forward(feats.contiguous(), weight.contiguous(), km, deterministic)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor | None, ...]:  # type: ignore[override]
        feats, weight = ctx.saved_tensors
        need_x, need_w = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        with torch.autocast(grad.device.type, enabled=False):
            dx, dw = conv_backward(
                grad.to(feats.dtype), feats.contiguous(), weight.contiguous(), ctx.km, ctx.deterministic,
                need_x, need_w,
            )
        return dx, dw, None, None
