"""Keep freed CPU memory in the process instead of handing it back to the OS (glibc's malloc).

glibc serves a block above its mmap threshold (which adapts, but never past 32 MiB) with a fresh
``mmap`` and unmaps it again on ``free``, so each such tensor is page-faulted in anew: 11 ms for
the 35 MB of a 92k × 96 float32 feature map on this project's VM, more than the batch norm that
writes it. A MinkUNet step at full resolution allocates dozens of those (features, their
gradients, the centre GEMM's output) and paid ~0.3 million page faults for them. With
:func:`keep_freed_memory` every block comes from the heap and freed memory stays there for the
next step (microbenchmark: batch norm forward + backward on 92k × 96 float32 48.8 → 21.6 ms; see
docs/benchmarks.md for the whole-model figures). The resident size then stays at the run's peak
instead of breathing with each step.

The ``lidarseg`` executable (every command, every rank) and the benchmark children apply it at
start; library users call it themselves if they want it. It is a process-wide setting, so it is
left alone where the user chose otherwise: ``LIDARSEG_MALLOC=system`` keeps glibc's defaults, and
so does a ``GLIBC_TUNABLES`` that sets any ``glibc.malloc`` tunable. Other C libraries (musl,
macOS, Windows) are left as they are.
"""

from __future__ import annotations

import ctypes
import os
import platform
import sys
from typing import Literal

ENV = "LIDARSEG_MALLOC"
"""``keep`` (default): :func:`keep_freed_memory` acts; ``system``: glibc's defaults stay."""

Policy = Literal["keep-freed", "system"]

_M_TRIM_THRESHOLD = -1  # glibc's <malloc.h> parameter numbers
_M_MMAP_MAX = -4
_TRIM_NEVER = 2**31 - 1
"""mallopt takes an int: trim only when 2 GiB sit free at the top of the heap."""


def keep_freed_memory() -> Policy:
    """Serve every allocation from glibc's heap and never trim it; the policy now in effect.

    ``"system"`` where this is not glibc, where the user chose (``LIDARSEG_MALLOC=system``, a
    ``glibc.malloc`` tunable in ``GLIBC_TUNABLES``), or where ``mallopt`` refused. Idempotent.
    """
    choice = os.environ.get(ENV, "keep").strip().lower()
    if choice == "system" or "glibc.malloc." in os.environ.get("GLIBC_TUNABLES", ""):
        return "system"
    if choice != "keep":
        sys.stderr.write(f"lidarseg: warning: {ENV}={choice!r} is neither 'keep' nor 'system'; using 'keep'\n")
    libc = _glibc()
    if libc is None:
        return "system"
    # no mmap'd blocks at all (the threshold itself cannot be raised past 32 MiB), and no trimming
    if libc.mallopt(_M_MMAP_MAX, 0) != 1 or libc.mallopt(_M_TRIM_THRESHOLD, _TRIM_NEVER) != 1:
        return "system"
    return "keep-freed"


def return_freed_memory() -> None:
    """Hand the heap's free memory back to the OS now (``malloc_trim``), e.g. before measuring a peak RSS.

    Works whatever the policy: the trim threshold only governs glibc's own trimming on ``free``.
    A no-op where this is not glibc.
    """
    libc = _glibc()
    if libc is not None:
        libc.malloc_trim(0)


def _glibc() -> ctypes.CDLL | None:
    """The process's C library if it is glibc (musl has a ``mallopt`` that ignores these), else ``None``."""
    if not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc":
        return None
    try:
        libc = ctypes.CDLL(None)
    except OSError:
        return None
    libc.mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    libc.mallopt.restype = ctypes.c_int
    libc.malloc_trim.argtypes = [ctypes.c_size_t]
    libc.malloc_trim.restype = ctypes.c_int
    return libc
