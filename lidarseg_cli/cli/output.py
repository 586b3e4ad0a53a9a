"""Output conventions: one JSON document on stdout for ``--json``, humans get rich, logs go to stderr."""

from __future__ import annotations

import json
import math
import sys
from typing import Any

from rich.console import Console


def _clean(value: Any) -> Any:
    """Make a payload strict JSON: NaN and infinities become null."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    return value


def emit_json(schema: str, payload: dict[str, Any]) -> None:
    """Print exactly one JSON document with a ``schema`` key on stdout."""
    document = {"schema": schema, **payload}
    sys.stdout.write(json.dumps(_clean(document), indent=2, allow_nan=False) + "\n")
    sys.stdout.flush()


def stdout() -> Console:
    """Console for the human-readable result of a command."""
    return Console(soft_wrap=False)


def stderr() -> Console:
    """Console for progress bars, logs and warnings."""
    return Console(stderr=True)
