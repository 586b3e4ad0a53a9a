"""Submanifold kernel maps by a merge join compiled with numba (the optional ``fast`` extra).

The torch builder (:func:`lidarseg_cli.backends.native.kernel_map.build_submanifold`) answers every
neighbour query with a binary search (``torch.searchsorted``, ≈ 30 ns a query, most of its time).
The queries of one kernel offset, ``key + offset``, are as sorted as the keys themselves, so a single
forward walk through the keys answers all of them — one pass per ``(d0, d1)`` row of the kernel,
O(n), no search at all.
The result is the torch builder's map exactly (same pairs, same order, same segments); the tests
compare the two on every kernel shape.

numba is imported lazily, on the first map of a scan with at least :data:`MIN_SITES` active sites,
so small scans, ``--help`` and processes that never build a large map do not pay for the import
(≈ 0.4 s, with the compiled code cached next to this file after the first run; ≈ 3 s to compile).
The walk runs on one thread and releases the GIL.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from functools import lru_cache
from typing import Any

import numpy as np
import torch

from lidarseg_cli.backends.native.numba_support import compile_cached, import_numba

MIN_SITES = 16_384
"""Below this many sites the torch builder is as fast as the numba one plus its call overhead."""
ENV = "LIDARSEG_NATIVE_MAPS"
"""Environment switch: ``torch`` forces the torch builder; ``auto`` (default) uses numba when installed."""


def wanted(n_sites: int, device: torch.device) -> bool:
    """Whether the map of ``n_sites`` sites on ``device`` should be built with numba (``auto``)."""
    if device.type != "cpu" or n_sites < MIN_SITES:
        return False
    if os.environ.get(ENV, "auto").strip().lower() == "torch":
        return False
    return _kernel() is not None


@lru_cache(maxsize=1)
def _kernel() -> Callable[..., Any] | None:
    """The compiled merge join, or ``None``: numba not installed, or installed but unusable (one warning)."""
    numba = import_numba()
    if numba is None:
        return None

    def merge_pairs(
        keys: np.ndarray, row_deltas: np.ndarray, k2: int, centre: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n = keys.shape[0]
        counts = np.zeros(centre, dtype=np.int64)
        src_buf = np.empty((centre, n), dtype=np.int32)
        dst_buf = np.empty((centre, n), dtype=np.int32)
        for r in range(row_deltas.shape[0]):
            d = row_deltas[r]
            j = 0
            for i in range(n):
                q = keys[i] + d  # the lowest candidate of this row; the others follow it in the keys
                while j < n and keys[j] < q:
                    j += 1
                jj = j
                for t in range(k2):
                    h = r * k2 + t
                    if h >= centre:
                        break
                    if jj < n and keys[jj] == q + t:
                        c = counts[h]
                        src_buf[h, c] = jj
                        dst_buf[h, c] = i
                        counts[h] = c + 1
                        jj += 1
        total = 0
        for h in range(centre):
            total += counts[h]
        src = np.empty(total, dtype=np.int64)
        dst = np.empty(total, dtype=np.int64)
        at = 0
        for h in range(centre):
            c = counts[h]
            src[at : at + c] = src_buf[h, :c]
            dst[at : at + c] = dst_buf[h, :c]
            at += c
        return src, dst, counts

    return compile_cached(numba, merge_pairs, nogil=True)


def half_pairs(
    sorted_keys: torch.Tensor, row_deltas: list[int], k2: int, centre: int
) -> tuple[torch.Tensor, torch.Tensor, list[int]]:
    """``(src, dst, counts)`` of the kernel indices below ``centre``: every ``(j, i)`` with ``key[j] = key[i] + d``.

    ``row_deltas`` are the key offsets of the lowest last-axis position of each ``(d0, d1)`` row of
    the kernel (``k2`` positions per row). One forward walk per row answers its ``k2`` offsets:
    the candidates along the last axis are adjacent in the sorted keys. Pairs come grouped by
    kernel index and, within one, ordered by ``i`` — the order of the torch builder.
    """
    kernel = _kernel()
    if kernel is None:
        raise RuntimeError("numba is not usable here: build the map with method='torch'")
    keys = sorted_keys.detach().cpu().contiguous().numpy()
    src, dst, counts = kernel(keys, np.asarray(row_deltas, dtype=np.int64), k2, centre)
    device = sorted_keys.device
    return torch.from_numpy(src).to(device), torch.from_numpy(dst).to(device), counts.tolist()
