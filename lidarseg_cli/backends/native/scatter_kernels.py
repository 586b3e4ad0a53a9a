"""The numba kernels of :mod:`~lidarseg_cli.backends.native.scatter_numba` (imported only with numba).

Module-level functions, so that numba caches their machine code next to this file: compiled once
per install, loaded in a fraction of a second afterwards.
"""

from __future__ import annotations

from typing import Any

import numba
import numpy as np
from llvmlite import ir  # numba's code generator, installed with it
from numba.extending import intrinsic

from lidarseg_cli.backends.native.numba_support import compile_cached


@intrinsic
def _bf16_to_f32(typingctx: Any, bits: Any) -> Any:
    """The float32 whose upper half is the bfloat16 bit pattern ``bits`` (exact)."""

    def codegen(context: Any, builder: Any, sig: Any, args: Any) -> Any:
        wide = builder.shl(builder.zext(args[0], ir.IntType(32)), ir.Constant(ir.IntType(32), 16))
        return builder.bitcast(wide, ir.FloatType())

    return numba.types.float32(numba.types.uint16), codegen


@intrinsic
def _f32_bits(typingctx: Any, value: Any) -> Any:
    """The IEEE bit pattern of a float32."""

    def codegen(context: Any, builder: Any, sig: Any, args: Any) -> Any:
        return builder.bitcast(args[0], ir.IntType(32))

    return numba.types.uint32(numba.types.float32), codegen


def _rows_float32(out: np.ndarray, src: np.ndarray, crow: np.ndarray, perm: np.ndarray, lo: int, hi: int) -> None:
    cols = out.shape[1]
    for r in range(lo, hi):
        for q in range(crow[r], crow[r + 1]):
            p = perm[q]
            for j in range(cols):
                out[r, j] += src[p, j]


def _rows_bfloat16(out: np.ndarray, src: np.ndarray, crow: np.ndarray, perm: np.ndarray, lo: int, hi: int) -> None:
    cols = out.shape[1]
    sixteen = np.uint32(16)
    acc = np.empty(cols, np.float32)
    for r in range(lo, hi):
        if crow[r + 1] == crow[r]:
            continue
        for j in range(cols):
            acc[j] = _bf16_to_f32(out[r, j])
        for q in range(crow[r], crow[r + 1]):
            p = perm[q]
            for j in range(cols):
                acc[j] += _bf16_to_f32(src[p, j])
        for j in range(cols):  # round to nearest even (a NaN sum is a quiet NaN and stays one)
            u = _f32_bits(acc[j])
            out[r, j] = np.uint16((u + np.uint32(0x7FFF) + ((u >> sixteen) & np.uint32(1))) >> sixteen)


rows_float32 = compile_cached(numba, _rows_float32, nogil=True)
rows_bfloat16 = compile_cached(numba, _rows_bfloat16, nogil=True)


def _blocks_float32(out: np.ndarray, src: np.ndarray, crow: np.ndarray, perm: np.ndarray, bounds: np.ndarray) -> None:
    for b in numba.prange(bounds.shape[0] - 1):
        rows_float32(out, src, crow, perm, bounds[b], bounds[b + 1])


def _blocks_bfloat16(out: np.ndarray, src: np.ndarray, crow: np.ndarray, perm: np.ndarray, bounds: np.ndarray) -> None:
    for b in numba.prange(bounds.shape[0] - 1):
        rows_bfloat16(out, src, crow, perm, bounds[b], bounds[b + 1])


blocks_float32 = compile_cached(numba, _blocks_float32, parallel=True, nogil=True)
"""``out[r] += Σ src[perm[crow[r]:crow[r + 1]]]`` for every row, the blocks ``bounds`` in parallel."""
blocks_bfloat16 = compile_cached(numba, _blocks_bfloat16, parallel=True, nogil=True)
"""The same on bfloat16 bit patterns (``uint16``), accumulated in float32 and rounded once per row."""
