"""Scatter-add through a precomputed CSR index, compiled with numba (the optional ``fast`` extra).

``out.index_add_(0, index, src)`` on CPU sorts ``index`` again on every call (a radix sort: about
5 ms for the 250k pairs of a 3³ map on 92k voxels, half of the whole scatter at 16–64 channels),
then sums each output row's sources in index order. One kernel map is scattered by every layer
that uses it, forward and backward, so here the sort is done once per map (:func:`build_csr`,
cached on the convolution's layout) and a call only sums: each output row is owned by one
thread, which adds its sources in pair order with float32 accumulation. The result is
``index_add_``'s bit for bit, in float32 and in bfloat16 (tested), and deterministic by
construction.

The row sums run in numba's parallel loop over :data:`CHUNKS` blocks of about equal pair counts,
on ``torch.get_num_threads()`` threads. (Python threads around a serial kernel were measured too:
2–3× faster than ``index_add_`` alone, but no faster inside a model, where torch's just-finished
OpenMP threads still hold the cores.) Two guards keep numba's threading layer safe to use from
a library: calls are serialised by a lock (numba's ``workqueue`` layer must not be entered by two
threads at once), and a process forked after a parallel call falls back to ``index_add_``
(numba terminates a forked child that starts GNU OpenMP again).
"""

from __future__ import annotations

import os
import threading
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import numpy as np
import torch

from lidarseg_cli.backends.native.numba_support import import_numba

MIN_ROWS = 16_384
"""Below this many source rows ``index_add_`` is as fast as the CSR sum plus its one-off sort."""
ENV = "LIDARSEG_NATIVE_SCATTER"
"""Environment switch: ``torch`` forces ``index_add_``; ``auto`` (default) uses numba when installed."""
DTYPES = (torch.float32, torch.bfloat16)
CHUNKS = 64
"""Blocks of rows per call, for the parallel loop to balance between its threads."""


@dataclass(frozen=True)
class Csr:
    """Target row ``r`` sums the source rows ``perm[crow[r]:crow[r + 1]]`` (ascending)."""

    crow: np.ndarray
    perm: np.ndarray
    _bounds: dict[int, np.ndarray] = field(default_factory=dict, compare=False, repr=False)

    def bounds(self, parts: int) -> np.ndarray:
        """Row boundaries of ``parts`` blocks with about equal numbers of source rows (cached)."""
        cached = self._bounds.get(parts)
        if cached is None:
            n = self.crow.shape[0] - 1
            targets = np.linspace(0, self.crow[-1], parts + 1)[1:-1]
            cuts = np.unique(np.concatenate([[0], np.searchsorted(self.crow, targets), [n]]))
            cached = self._bounds[parts] = cuts.astype(np.int64)
        return cached


def build_csr(index: torch.Tensor, n_rows: int) -> Csr:
    """The CSR form of ``index`` (target row of every source row) for targets ``0 <= r < n_rows``."""
    idx = index.detach().to("cpu", torch.int64)
    perm = torch.argsort(idx, stable=True)
    crow = torch.zeros(n_rows + 1, dtype=torch.int64)
    torch.cumsum(torch.bincount(idx, minlength=n_rows), 0, out=crow[1:])
    return Csr(crow.numpy(), perm.numpy())


def wanted(out: torch.Tensor, src: torch.Tensor) -> bool:
    """Whether ``out += scatter(src)`` should go through :func:`scatter_add` (``auto``)."""
    if out.device.type != "cpu" or out.dtype not in DTYPES or src.dtype != out.dtype:
        return False
    if src.dim() != 2 or out.dim() != 2 or src.shape[0] < MIN_ROWS:
        return False
    if not (out.is_contiguous() and src.is_contiguous()):
        return False
    if os.environ.get(ENV, "auto").strip().lower() == "torch" or _STATE.forked:
        return False
    return _kernels() is not None


def scatter_add(out: torch.Tensor, src: torch.Tensor, csr: Csr) -> None:
    """``out.index_add_(0, index, src)`` for the ``index`` that ``csr`` was built from, in place.

    ``out`` and ``src`` are contiguous 2-D CPU tensors of one dtype (float32 or bfloat16) and
    ``src`` has ``len(csr.perm)`` rows; :func:`wanted` checks all of this.
    """
    kernels = _kernels()
    if kernels is None:
        raise RuntimeError("numba is not usable here: scatter with index_add_")
    if out.dtype == torch.float32:
        kernel, o, s = kernels["float32"], out.detach().numpy(), src.detach().numpy()
    else:  # bfloat16 as its raw 16-bit patterns
        kernel = kernels["bfloat16"]
        o = out.detach().view(torch.int16).numpy().view(np.uint16)
        s = src.detach().view(torch.int16).numpy().view(np.uint16)
    _launch(kernel, o, s, csr.crow, csr.perm, csr.bounds(CHUNKS))


def _launch(kernel: Callable[..., Any], *args: np.ndarray) -> None:
    """One parallel numba call at torch's thread count, under the lock, torch's count kept."""
    numba = import_numba()
    threads = torch.get_num_threads()
    with _STATE.lock:
        numba.set_num_threads(max(1, min(threads, numba.config.NUMBA_NUM_THREADS)))
        _STATE.launched = True
        kernel(*args)
    if torch.get_num_threads() != threads:
        # numba's OpenMP pool, started on the first call, sets the OpenMP thread count that torch
        # reads too (to every core): put torch's back, or a one-thread DDP rank would run on two
        torch.set_num_threads(threads)


class _State:
    """The lock around numba's parallel loops, and whether this process may still start them."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.launched = False
        self.forked = False

    def after_fork_in_child(self) -> None:
        self.lock = threading.Lock()
        self.forked = self.forked or self.launched


_STATE = _State()
os.register_at_fork(after_in_child=_STATE.after_fork_in_child)


@lru_cache(maxsize=1)
def _kernels() -> dict[str, Callable[..., Any]] | None:
    """The compiled float32 and bfloat16 row sums, or ``None`` without a usable numba."""
    if import_numba() is None:
        return None
    try:
        from lidarseg_cli.backends.native import scatter_kernels  # needs numba

        kernels = {"float32": scatter_kernels.blocks_float32, "bfloat16": scatter_kernels.blocks_bfloat16}
        # compile (or load) both now on two rows, so that a numba that cannot falls back here, not mid-model
        crow, perm, bounds = np.array([0, 1, 2]), np.array([1, 0]), np.array([0, 2])
        _launch(kernels["float32"], np.zeros((2, 1), np.float32), np.ones((2, 1), np.float32), crow, perm, bounds)
        _launch(kernels["bfloat16"], np.zeros((2, 1), np.uint16), np.ones((2, 1), np.uint16), crow, perm, bounds)
    except Exception as exc:  # e.g. a numba or llvmlite too old for these kernels
        warnings.warn(f"numba cannot compile the native scatter ({exc}); it uses index_add_", stacklevel=3)
        return None
    return kernels
