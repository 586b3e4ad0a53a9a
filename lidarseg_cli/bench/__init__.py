"""Benchmarks of the sparse backends (``lidarseg bench-backend``).

``benchmark_ops`` and ``render_ops_table`` live in :mod:`lidarseg_cli.bench.ops`; they are loaded
lazily here so that ``python -m lidarseg_cli.bench.ops`` runs the module only once.
"""

from __future__ import annotations

from typing import Any

__all__ = ["benchmark_ops", "render_ops_table"]


def __getattr__(name: str) -> Any:
    if name in __all__:
        from lidarseg_cli.bench import ops

        return getattr(ops, name)
    raise AttributeError(name)
