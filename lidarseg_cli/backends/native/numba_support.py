"""The one place the native backend imports the optional numba (the ``fast`` extra) and compiles with it."""

from __future__ import annotations

import warnings
from collections.abc import Callable
from functools import lru_cache
from typing import Any


@lru_cache(maxsize=1)
def import_numba() -> Any | None:
    """The numba module, or ``None``: not installed (silently), or installed but unusable (one warning)."""
    try:
        import numba
    except Exception as exc:  # e.g. a numba too old for the installed numpy
        if not (isinstance(exc, ModuleNotFoundError) and exc.name == "numba"):
            warnings.warn(f"numba is installed but cannot be imported ({exc}); native uses torch", stacklevel=3)
        return None
    return numba


def compile_cached(numba: Any, fn: Callable[..., Any], **options: Any) -> Callable[..., Any]:
    """``numba.njit(fn)`` with its machine code cached next to this package (compiled once per install).

    Falls back to compiling in every process where no cache location is writable (read-only
    install, no home directory).
    """
    try:
        return numba.njit(cache=True, **options)(fn)  # type: ignore[no-any-return]
    except RuntimeError:
        return numba.njit(**options)(fn)  # type: ignore[no-any-return]
