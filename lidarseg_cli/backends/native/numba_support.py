"""The one place that decides whether numba (the optional ``fast`` extra) is usable, and compiles with it.

numba is imported lazily, on the first large map or scatter, so small scans, ``--help`` and
processes that never need it do not pay for the import. A missing numba is silent (the torch paths
run); a numba that is installed but cannot be imported warns once.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from functools import lru_cache
from types import ModuleType
from typing import Any


@lru_cache(maxsize=1)
def numba_module() -> ModuleType | None:
    """``numba``, or ``None`` when it is not installed or cannot be imported (then one warning)."""
    try:
        import numba
    except Exception as exc:  # not installed (silently), or e.g. a numba too old for the installed numpy
        if not (isinstance(exc, ModuleNotFoundError) and exc.name == "numba"):
            warnings.warn(
                f"numba is installed but cannot be imported ({exc}); the native backend uses torch", stacklevel=3
            )
        return None
    return numba


def jit(fn: Callable[..., Any], **options: Any) -> Callable[..., Any]:
    """``numba.njit(fn, cache=True, nogil=True, **options)``; uncached where numba finds no writable cache location.

    A read-only install with no home directory makes ``cache=True`` raise at decoration time; the
    function is then compiled once per process instead.
    """
    numba = numba_module()
    if numba is None:
        raise RuntimeError("numba is not usable here")
    try:
        return numba.njit(cache=True, nogil=True, **options)(fn)  # type: ignore[no-any-return]
    except RuntimeError:
        return numba.njit(nogil=True, **options)(fn)  # type: ignore[no-any-return]
