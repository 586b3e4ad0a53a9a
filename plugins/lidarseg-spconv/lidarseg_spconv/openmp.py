"""Run spconv's CPU kernels on one OpenMP thread: its scatter-add is not thread-safe.

spconv 2.3.8's ``scatter_add_cpu`` (``GatherCPU::scatter_add``) runs an OpenMP ``kernel_1d`` whose
lambda captures the row pointers ``buf``/``out_ptr`` *by reference*, so all threads share them:
with more than one thread some rows are added to the wrong output (a few hundred rows of a
submanifold conv on a real scan, silently). The wheel bundles its own ``libgomp`` under a renamed
file, but its OpenMP symbols bind to the runtime that torch already loaded into the process, so
it is torch's thread count that decides; ``omp_set_num_threads`` on the bundled copy alone does not
help (measured). :func:`single_threaded` therefore sets *every* OpenMP runtime loaded in the process
(torch's through ``torch.set_num_threads``) to one thread for the duration of a spconv call and
restores the previous counts afterwards. The price: spconv's CPU convolutions, GEMMs included, run
on one core.
"""

from __future__ import annotations

import ctypes
from collections.abc import Iterator
from contextlib import contextmanager
from functools import lru_cache

import torch


@lru_cache(maxsize=1)
def openmp_runtimes() -> tuple[ctypes.CDLL, ...]:
    """Every OpenMP runtime (``libgomp``/``libiomp``) mapped into this process (after ``import spconv``)."""
    try:
        with open("/proc/self/maps") as maps:
            paths = {line.split()[-1] for line in maps if "libgomp" in line or "libiomp" in line}
    except OSError:
        paths = set()
    runtimes = []
    for path in sorted(paths):
        try:
            runtimes.append(ctypes.CDLL(path))
        except OSError:
            continue
    return tuple(runtimes)


@contextmanager
def single_threaded(runtimes: tuple[ctypes.CDLL, ...]) -> Iterator[None]:
    """Run the block with torch and every runtime in ``runtimes`` limited to one OpenMP thread."""
    torch_threads = torch.get_num_threads()
    previous = [int(rt.omp_get_max_threads()) for rt in runtimes]
    torch.set_num_threads(1)
    for rt in runtimes:
        rt.omp_set_num_threads(1)
    try:
        yield
    finally:
        for rt, n in zip(runtimes, previous, strict=True):
            rt.omp_set_num_threads(n)
        torch.set_num_threads(torch_threads)


def set_threads(runtimes: tuple[ctypes.CDLL, ...], n: int) -> None:
    """Set torch's and the given runtimes' thread counts (the tests use it to expose the race)."""
    torch.set_num_threads(n)
    for rt in runtimes:
        rt.omp_set_num_threads(n)
