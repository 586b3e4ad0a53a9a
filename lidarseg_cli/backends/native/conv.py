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
    """Grow-only scratch buffers keyed by (slot, dtype, device); views are handed out, never kept.

    The forward and the backward share the slots ``"in"`` (``C_in`` wide) and ``"out"`` (``C_out``
    wide), so one model needs two buffers per dtype whatever its depth, and their pages stay
    mapped. ``tag``/``holds`` let the backward skip re-gathering the inputs the forward left in
    ``"in"`` when no other convolution ran in between (e.g. the last layer of a network).
    """

    def __init__(self) -> None:
        self._buffers: dict[tuple[str, torch.dtype, torch.device], torch.Tensor] = {}
        self._tags: dict[tuple[str, torch.dtype, torch.device], tuple[Any, ...]] = {}

    def get(self, slot: str, rows: int, cols: int, like: torch.Tensor) -> torch.Tensor:
        need = rows * cols
        key = (slot, like.dtype, like.device)
        self._tags.pop(key, None)  # whoever asks for a slot overwrites it
        buf = self._buffers.get(key)
        if buf is None or buf.numel() < need:
            # A normal tensor even under inference_mode: an inference tensor could not be written
            # later outside it (evaluation, then training or TTA, in one process).
            with torch.inference_mode(False):
                buf = torch.empty(need + need // 4 + 1024, dtype=like.dtype, device=like.device)
            self._buffers[key] = buf
        return buf[:need].view(rows, cols)

    def tag(self, slot: str, like: torch.Tensor, km: KernelMap, src: torch.Tensor) -> None:
        """Record that slot ``slot`` holds ``src[km.in_idx]`` (strong references: no id reuse)."""
        self._tags[(slot, like.dtype, like.device)] = (km, src, src.data_ptr(), src._version, src.shape)

    def holds(self, slot: str, like: torch.Tensor, km: KernelMap, src: torch.Tensor) -> bool:
        """Whether slot ``slot`` still holds ``src[km.in_idx]`` exactly as tagged."""
        t = self._tags.get((slot, like.dtype, like.device))
        return (
            t is not None
            and t[0] is km
            and t[2] == src.data_ptr()
            and t[3] == src._version
            and t[4] == src.shape
            and t[1].dtype == src.dtype
        )

    def clear(self) -> None:
        """Free every buffer (e.g. after a benchmark or before a memory-heavy phase)."""
        self._buffers.clear()
        self._tags.clear()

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
    """``Y [n_out, C_out]`` of the map ``km`` with canonical weight ``[K, C_in, C_out]`` (no autograd).

    The centre (identity) offset initialises the output with one dense GEMM (no memset, no
    gather/scatter); the other offsets are gathered once, multiplied segment by segment into a
    reused workspace and scattered with one ``index_add_``.
    """
    cin, cout = int(weight.shape[1]), int(weight.shape[2])
    centre = km.centre
    out = torch.mm(feats, weight[centre]) if centre is not None else feats.new_zeros(km.n_out, cout)
    pairs = int(km.in_idx.numel())
    if pairs:
        gathered = WORKSPACE.get("in", pairs, cin, feats)
        torch.index_select(feats, 0, km.in_idx, out=gathered)
        prod = WORKSPACE.get("out", pairs, cout, feats)
        for k, start, count in km.segments:
            torch.mm(gathered[start : start + count], weight[k], out=prod[start : start + count])
        _scatter(out, km.out_idx, prod, km, deterministic)
        if not feats.is_inference():  # inference tensors have no version counter, and no backward follows
            WORKSPACE.tag("in", feats, km, feats)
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
    """Gradients ``(dX, dW)`` of :func:`conv_forward`; skipped ones are ``None``.

    ``dY`` is gathered once (``"out"`` slot) and serves both ``dW_k = X[in_k]ᵀ·dY[out_k]`` and
    ``dX[in_k] += dY[out_k]·W_kᵀ``; the gathered inputs (``"in"`` slot, reused from the forward
    when still there) are overwritten segment by segment with the ``dX`` products once their
    ``dW`` is done, then scattered with one ``index_add_``.
    """
    cin, cout = int(weight.shape[1]), int(weight.shape[2])
    grad = grad.contiguous()
    dx = dw = None
    centre = km.centre
    if need_x:
        dx = torch.mm(grad, weight[centre].t()) if centre is not None else feats.new_zeros(km.n_in, cin)
    if need_w:
        dw = torch.empty_like(weight)
        done = {k for k, _, _ in km.segments}
        if centre is not None:
            torch.mm(feats.t(), grad, out=dw[centre])
            done.add(centre)
        for k in range(int(weight.shape[0])):
            if k not in done:
                dw[k].zero_()
    pairs = int(km.in_idx.numel())
    if pairs and (need_x or need_w):
        g_in = None
        if need_w:
            reuse = WORKSPACE.holds("in", feats, km, feats)
            if reuse:  # the forward's gather is still in the slot: take it without re-gathering
                g_in = WORKSPACE.get("in", pairs, cin, feats)
        g_out = WORKSPACE.get("out", pairs, cout, grad)
        torch.index_select(grad, 0, km.out_idx, out=g_out)
        if g_in is None:
            g_in = WORKSPACE.get("in", pairs, cin, grad)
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
                grad.to(feats.dtype),
                feats.contiguous(),
                weight.contiguous(),
                ctx.km,
                ctx.deterministic,
                need_x,
                need_w,
            )
        return dx, dw, None, None
