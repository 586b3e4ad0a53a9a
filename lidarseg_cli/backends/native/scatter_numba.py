"""The convolutions' scatter-add (``out.index_add_(0, index, src)``) compiled with numba (the ``fast`` extra).

torch's CPU ``index_add_`` along rows walks the index on one thread and adds row by row through a
BLAS ``axpy`` call, whose call overhead dominates at the 16–128 channels of a sparse convolution's
row; for bfloat16 it accumulates in float32 through a scalar loop. Here the columns are split into
bands of whole cache lines, one thread per band, and each thread walks every pair of its band in
index order: no two threads touch the same cache line, no atomics, and every element receives its
additions in exactly the order ``index_add_`` uses — so the result is the same, bit for bit, and
deterministic. bfloat16 accumulates into a float32 copy of ``out`` (as torch does) and is rounded
once at the end.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from functools import lru_cache
from typing import Any

import numpy as np
import torch

from lidarseg_cli.backends.native.numba_support import jit, numba_module

MIN_PAIRS = 8_192
"""Below this many rows to add, ``index_add_`` is as fast as the compiled loop plus its call overhead."""
ENV = "LIDARSEG_NATIVE_SCATTER"
"""Environment switch: ``torch`` forces ``index_add_``; ``auto`` (default) uses numba when installed."""
MAX_COLS = 128
"""Wider rows are memory-bound either way: there ``index_add_``'s per-row overhead no longer shows."""
BAND_BYTES = 64
"""Columns per thread come in multiples of one cache line of ``out`` (16 float32 values)."""


def wanted(out: torch.Tensor, src: torch.Tensor) -> bool:
    """Whether the scatter of ``src`` into ``out`` should run compiled (``auto``)."""
    if out.device.type != "cpu" or out.dim() != 2 or src.shape[0] < MIN_PAIRS or out.shape[1] > MAX_COLS:
        return False
    if out.dtype not in (torch.float32, torch.bfloat16) or src.dtype != out.dtype:
        return False
    if os.environ.get(ENV, "auto").strip().lower() == "torch":
        return False
    return _kernels() is not None


@lru_cache(maxsize=1)
def _kernels() -> dict[str, Callable[..., Any]] | None:
    """The compiled scatters (float32 rows, bfloat16 rows into float32), or ``None`` without numba."""
    numba = numba_module()
    if numba is None:
        return None
    from llvmlite import ir
    from numba import types
    from numba.extending import intrinsic

    @intrinsic  # type: ignore[misc]
    def bits_to_float32(typingctx: Any, bits: Any) -> Any:
        """Reinterpret a uint32 as the float32 with the same bits (a bfloat16 is the top half)."""
        sig = types.float32(types.uint32)

        def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
            return builder.bitcast(args[0], ir.FloatType())

        return sig, codegen

    # One-dimensional row slices: LLVM vectorises these loops (2-D indexing stays scalar, ≈ 4× slower).
    def add_float32(out: np.ndarray, index: np.ndarray, src: np.ndarray, bands: np.ndarray) -> None:
        for b in numba.prange(bands.shape[0] - 1):
            lo, hi = bands[b], bands[b + 1]
            for p in range(index.shape[0]):
                o = out[index[p], lo:hi]
                s = src[p, lo:hi]
                for c in range(o.shape[0]):
                    o[c] += s[c]

    def add_bfloat16(out: np.ndarray, index: np.ndarray, src: np.ndarray, bands: np.ndarray) -> None:
        for b in numba.prange(bands.shape[0] - 1):
            lo, hi = bands[b], bands[b + 1]
            for p in range(index.shape[0]):
                o = out[index[p], lo:hi]
                s = src[p, lo:hi]
                for c in range(o.shape[0]):
                    o[c] += bits_to_float32(np.uint32(s[c]) << np.uint32(16))

    return {
        "float32": jit(add_float32, parallel=True, error_model="numpy"),
        "bfloat16": jit(add_bfloat16, parallel=True, error_model="numpy"),
    }


def _bands(cols: int, threads: int) -> np.ndarray:
    """Column boundaries of at most ``threads`` bands, each a whole number of cache lines of float32."""
    lines = -(-cols // (BAND_BYTES // 4))
    n = max(1, min(threads, lines))
    cuts = [min(cols, (lines * i // n) * (BAND_BYTES // 4)) for i in range(n + 1)]
    cuts[-1] = cols
    return np.asarray(cuts, dtype=np.int64)


def index_add_rows(out: torch.Tensor, index: torch.Tensor, src: torch.Tensor) -> None:
    """``out.index_add_(0, index, src)`` on CPU float32 or bfloat16, compiled; same result bit for bit."""
    kernels = _kernels()
    if kernels is None:
        raise RuntimeError("numba is not usable here: use torch's index_add_")
    numba = numba_module()
    assert numba is not None
    threads = max(1, min(torch.get_num_threads(), numba.config.NUMBA_NUM_THREADS))
    numba.set_num_threads(threads)
    idx = index.contiguous().numpy()
    bands = _bands(int(out.shape[1]), threads)
    if out.dtype == torch.float32:
        target = out if out.is_contiguous() else out.contiguous()
        kernels["float32"](target.numpy(), idx, src.contiguous().numpy(), bands)
        if target is not out:
            out.copy_(target)
        return
    acc = out.float()  # torch's bfloat16 index_add_ accumulates in float32 too, rounding once at the end
    bits = src.contiguous().view(torch.int16).numpy().view(np.uint16)
    kernels["bfloat16"](acc.numpy(), idx, bits, bands)
    out.copy_(acc)
