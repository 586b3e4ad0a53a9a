"""Gather → GEMM per kernel offset → scatter-add, with a hand-written backward.

Forward: ``Y = X[centre-identity] @ W_c + scatter_out(Σ_k X[in_k] @ W_k)``.
Backward: ``dX = dY @ W_cᵀ + scatter_in(Σ_k dY[out_k] @ W_kᵀ)``, ``dW_k = X[in_k]ᵀ @ dY[out_k]``.
Offset by offset, the pairs are gathered into a small reused buffer and multiplied from there
while it is still in cache; the products go into a map-sized workspace, which one call scatters.
Gathering the whole map into one map-sized buffer first was measured slower: the gather then
writes, and every GEMM reads, tens of megabytes that no cache holds (one 3³ forward on 92k
voxels at 64 / 96 channels: 37 / 80 ms against 27 / 58 ms). The workspaces persist across calls
so large buffers are not page-faulted in again for every layer (SPEC §8). On CPU with numba
installed the scatter sums each output row through the map's CSR index, sorted once per map
(:mod:`~lidarseg_cli.backends.native.scatter_numba`), otherwise it is one ``index_add_``, which
sorts its index on every call. In deterministic mode without numba the scatter runs segment by
segment: indices are unique within a segment, so no two writes to a row ever race, on CPU or CUDA.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import torch

from lidarseg_cli.backends.native import scatter_numba
from lidarseg_cli.backends.native.kernel_map import KernelMap


class Workspace:
    """Grow-only scratch buffers keyed by (slot, dtype, device); views are handed out, never kept.

    Slots: ``"in"`` and ``"out"`` hold a whole map's products (``C_in`` / ``C_out`` wide: the
    backward's ``dX`` terms, the forward's ``Y`` terms), ``"seg_in"`` and ``"seg_out"`` one
    offset's gathered rows. One model needs four buffers per dtype whatever its depth, and their
    pages stay mapped.
    """

    def __init__(self) -> None:
        self._buffers: dict[tuple[str, torch.dtype, torch.device], torch.Tensor] = {}

    def get(self, slot: str, rows: int, cols: int, like: torch.Tensor) -> torch.Tensor:
        need = rows * cols
        key = (slot, like.dtype, like.device)
        buf = self._buffers.get(key)
        if buf is None or buf.numel() < need:
            # A normal tensor even under inference_mode: an inference tensor could not be written
            # later outside it (evaluation, then training or TTA, in one process).
            with torch.inference_mode(False):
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


Side = Literal["in", "out"]
"""Which sites a scatter writes: the map's outputs (forward) or its inputs (``dX`` of the backward)."""


@dataclass(frozen=True)
class Layout:
    """Where the pairs of a map sit in the workspaces: one row per pair, segment by segment.

    The plain layout is the map itself. The *padded* layout (low-precision GEMMs on CPU) rounds
    every segment up to one of a few row counts per octave (:func:`bucket_rows`), so the GEMM
    shapes repeat across layers, levels and scans: oneDNN JIT-compiles a bfloat16/float16 kernel
    per shape (~0.6 ms each, measured) and keeps only 1,024 in its cache, which one training step
    with exact counts overflows. Padding rows gather an arbitrary valid row and are zeroed right
    after every gather (the rows of a segment past its ``counts`` entry), so they contribute exact
    zeros to every product and scatter.
    """

    in_idx: torch.Tensor
    out_idx: torch.Tensor
    segments: tuple[tuple[int, int, int], ...]
    """``(offset, first row, rows)`` per segment, padding included."""
    counts: tuple[int, ...]
    """The map's own pairs per segment: the first ``counts[s]`` rows of segment ``s``; the rest is padding."""
    rows: int
    n_in: int
    n_out: int
    _csr: dict[str, scatter_numba.Csr] = field(default_factory=dict, compare=False, repr=False)

    @property
    def widest(self) -> int:
        """Rows of the largest segment: the size of a one-segment gather buffer."""
        return max((size for _, _, size in self.segments), default=0)

    def csr(self, side: Side) -> scatter_numba.Csr:
        """The CSR index of the scatter onto the ``side`` sites, built on first use (one sort per map)."""
        cached = self._csr.get(side)
        if cached is None:
            index, rows = (self.out_idx, self.n_out) if side == "out" else (self.in_idx, self.n_in)
            cached = self._csr[side] = scatter_numba.build_csr(index, rows)
        return cached


ROW_STEPS_PER_OCTAVE = 8
"""Padded segment sizes per octave: at most 1/8 (on average ~1/16) extra GEMM rows."""
MIN_ROW_STEP = 32


def bucket_rows(count: int) -> int:
    """``count`` rounded up to a multiple of ``max(MIN_ROW_STEP, 2^⌊log2 count⌋ / ROW_STEPS_PER_OCTAVE)``."""
    if count <= 0:
        return 0
    step = max(MIN_ROW_STEP, (1 << (count.bit_length() - 1)) // ROW_STEPS_PER_OCTAVE)
    return -(-count // step) * step


def needs_padding(like: torch.Tensor) -> bool:
    """Whether GEMMs on ``like``'s dtype and device JIT a kernel per shape (oneDNN low precision on CPU)."""
    return like.device.type == "cpu" and like.dtype in (torch.bfloat16, torch.float16)


def layout(km: KernelMap, like: torch.Tensor) -> Layout:
    """The (cached) workspace layout of ``km`` for GEMMs on ``like``'s dtype and device."""
    padded = needs_padding(like)
    cached = km.derived.get(("layout", padded))
    if cached is not None:
        return cached  # type: ignore[no-any-return]
    pairs = int(km.in_idx.numel())
    if not padded:
        counts = tuple(count for _, _, count in km.segments)
        lay = Layout(km.in_idx, km.out_idx, km.segments, counts, pairs, km.n_in, km.n_out)
    else:
        device = km.in_idx.device
        segments, shifts, counts = [], [], []
        row = 0
        for k, start, count in km.segments:
            size = bucket_rows(count)
            segments.append((k, row, size))
            shifts.append(row - start)
            counts.append(count)
            row += size
        total = row
        new_pos = torch.arange(pairs, device=device)
        if segments:
            new_pos += torch.repeat_interleave(
                torch.tensor(shifts, device=device), torch.tensor(counts, device=device), output_size=pairs
            )
        # padding rows point at distinct valid rows (no hot spot in the scatter; they add zeros)
        in_idx = torch.arange(total, device=device) % max(km.n_in, 1)
        out_idx = torch.arange(total, device=device) % max(km.n_out, 1)
        in_idx[new_pos] = km.in_idx
        out_idx[new_pos] = km.out_idx
        lay = Layout(in_idx, out_idx, tuple(segments), tuple(counts), total, km.n_in, km.n_out)
    km.derived[("layout", padded)] = lay
    return lay


def _gather(src: torch.Tensor, index: torch.Tensor, lay: Layout, segment: int, buf: torch.Tensor) -> torch.Tensor:
    """``src[index]`` for the rows of segment ``segment``, written to the head of ``buf``; padding rows zeroed."""
    _, start, size = lay.segments[segment]
    rows = buf[:size]
    torch.index_select(src, 0, index[start : start + size], out=rows)
    count = lay.counts[segment]
    if count < size:
        rows[count:].zero_()
    return rows


def _scatter(out: torch.Tensor, side: Side, src: torch.Tensor, lay: Layout, deterministic: bool) -> None:
    """``out[index[p]] += src[p]`` for the ``side`` index of ``lay``.

    Through the map's CSR index with numba where installed (no sort per call; bitwise equal to
    ``index_add_`` and deterministic), else one ``index_add_``, or segment by segment when
    ``deterministic`` (no two writes to a row race within a segment).
    """
    if scatter_numba.wanted(out, src):
        scatter_numba.scatter_add(out, src, lay.csr(side))
        return
    index = lay.out_idx if side == "out" else lay.in_idx
    if deterministic:
        for _, start, count in lay.segments:
            out.index_add_(0, index[start : start + count], src[start : start + count])
    else:
        out.index_add_(0, index, src)


def conv_forward(feats: torch.Tensor, weight: torch.Tensor, km: KernelMap, deterministic: bool) -> torch.Tensor:
    """``Y [n_out, C_out]`` of the map ``km`` with canonical weight ``[K, C_in, C_out]`` (no autograd).

    The centre (identity) offset initialises the output with one dense GEMM (no memset, no
    gather/scatter); every other offset's rows are gathered into a one-segment buffer and
    multiplied into the map-sized ``"out"`` workspace, which is scattered in one call.
    """
    cin, cout = int(weight.shape[1]), int(weight.shape[2])
    centre = km.centre
    out = torch.mm(feats, weight[centre]) if centre is not None else feats.new_zeros(km.n_out, cout)
    if int(km.in_idx.numel()):
        lay = layout(km, feats)
        buf = WORKSPACE.get("seg_in", lay.widest, cin, feats)
        prod = WORKSPACE.get("out", lay.rows, cout, feats)
        for s, (k, start, size) in enumerate(lay.segments):
            torch.mm(_gather(feats, lay.in_idx, lay, s, buf), weight[k], out=prod[start : start + size])
        _scatter(out, "out", prod, lay, deterministic)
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

    Offset by offset, ``dY[out_k]`` (and ``X[in_k]`` when ``dW`` is needed) are gathered into
    one-segment buffers that serve both ``dW_k = X[in_k]ᵀ·dY[out_k]`` and the ``dX`` terms
    ``dY[out_k]·W_kᵀ``; those go into the map-sized ``"in"`` workspace, scattered in one call.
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
    if int(km.in_idx.numel()) and (need_x or need_w):
        lay = layout(km, grad)
        buf_out = WORKSPACE.get("seg_out", lay.widest, cout, grad)
        buf_in = WORKSPACE.get("seg_in", lay.widest, cin, grad) if dw is not None else None
        prod = WORKSPACE.get("in", lay.rows, cin, grad) if dx is not None else None
        for s, (k, start, size) in enumerate(lay.segments):
            g_out = _gather(grad, lay.out_idx, lay, s, buf_out)
            if dw is not None and buf_in is not None:
                torch.mm(_gather(feats, lay.in_idx, lay, s, buf_in).t(), g_out, out=dw[k])
            if prod is not None:
                torch.mm(g_out, weight[k].t(), out=prod[start : start + size])
        if dx is not None and prod is not None:
            _scatter(dx, "in", prod, lay, deterministic)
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
