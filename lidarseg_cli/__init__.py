"""lidarseg: train, evaluate, benchmark and run LiDAR semantic-segmentation models."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from lidarseg_cli.api import load as load

__version__ = "0.1.0"
__all__ = ["__version__", "load"]


def __getattr__(name: str) -> Any:
    """``lidarseg_cli.load`` (the Python API, :func:`lidarseg_cli.api.load`), imported on first use so that
    ``import lidarseg_cli`` and the CLI's start stay free of torch and numpy."""
    if name == "load":
        from lidarseg_cli.api import load

        return load
    raise AttributeError(f"module 'lidarseg_cli' has no attribute {name!r}")
