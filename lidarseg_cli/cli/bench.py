"""``lidarseg bench-backend``: time sparse backends on a real scan."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from lidarseg_cli.cli.options import DeviceOption, JsonOption
from lidarseg_cli.errors import NotBuiltError


def bench_backend(
    backends: Annotated[
        list[str] | None, typer.Option("--backend", "-b", help="Backend to time (repeatable; default native).")
    ] = None,
    all_backends: Annotated[bool, typer.Option("--all", help="Every installed backend, side by side.")] = False,
    scan: Annotated[Path | None, typer.Option("--scan", help="Scan to time on (.bin, SemanticKITTI format).")] = None,
    threads: Annotated[int, typer.Option("--threads", help="CPU threads (torch.set_num_threads).")] = 2,
    device: DeviceOption = "cpu",
    as_json: JsonOption = False,
) -> None:
    """Time the sparse-convolution ops of a backend on a real scan (kernel maps, forward, backward, GFLOP/s)."""
    raise NotBuiltError("`lidarseg bench-backend` is not built yet: it lands with the native backend")
