"""``lidarseg bench-backend``: time sparse backends on a real scan."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from lidarseg_cli.cli.options import JsonOption
from lidarseg_cli.cli.output import emit_json, stdout
from lidarseg_cli.errors import UsageError

OPS_HELP = "subm_k3, down_k2s2, up_k2s2, down_k3s2p1"


def bench_backend(
    backends: Annotated[
        list[str] | None, typer.Option("--backend", "-b", help="Backend to time (repeatable; default: native).")
    ] = None,
    all_backends: Annotated[bool, typer.Option("--all", help="Every installed backend, one after the other.")] = False,
    scan: Annotated[
        Path | None,
        typer.Option("--scan", help="Scan to time on (.bin, SemanticKITTI format); default: the shared real scan."),
    ] = None,
    voxel_size: Annotated[float, typer.Option("--voxel-size", help="Voxel edge in metres.")] = 0.05,
    ops: Annotated[str, typer.Option("--ops", help=f"Comma-separated ops: {OPS_HELP}.")] = "subm_k3,down_k2s2,up_k2s2",
    dtypes: Annotated[str, typer.Option("--dtypes", help="Comma-separated: float32, bfloat16, float16.")] = (
        "float32,bfloat16"
    ),
    threads: Annotated[int, typer.Option("--threads", min=1, help="CPU threads (torch.set_num_threads).")] = 2,
    repeats: Annotated[int, typer.Option("--repeats", min=1, help="Timed runs per figure (median reported).")] = 5,
    warmup: Annotated[int, typer.Option("--warmup", min=0, help="Untimed runs before timing.")] = 2,
    device: Annotated[str, typer.Option("--device", help="cpu, cuda or cuda:N.")] = "cpu",
    as_json: JsonOption = False,
) -> None:
    """Time each sparse-convolution op of a backend on a real scan.

    For every op and channel width (4→32, 32→32, 64→64, 128→128): kernel-map build time, forward,
    forward+backward (median of --repeats after --warmup, with the spread), neighbour pairs, achieved
    GFLOP/s (2 × pairs × Cin × Cout per pass) and the fraction of this machine's matrix-multiply
    ceiling, measured with torch.mm in the same run. JSON schema: lidarseg.bench-ops/1 (one document
    per run; several backends give {"schema": "lidarseg.bench-ops/1", "runs": [...]}).
    """
    from lidarseg_cli.bench.ops import DEFAULT_SCAN, OPS, benchmark_ops, render_ops_table
    from lidarseg_cli.cli.output import stderr
    from lidarseg_cli.engine.device import load_backend, resolve_device
    from lidarseg_cli.plugins import PluginRegistry

    names = list(backends or [])
    if all_backends:
        names = PluginRegistry().names("backends")
    names = names or ["native"]
    wanted_ops = tuple(o.strip() for o in ops.split(",") if o.strip())
    unknown = [o for o in wanted_ops if o not in OPS]
    if unknown:
        raise UsageError(f"unknown op(s) {', '.join(unknown)}", hint=f"choose from {OPS_HELP}")
    scan = scan or DEFAULT_SCAN
    target = resolve_device(device)
    for name in names:  # refuse unusable backends before any timing starts
        load_backend(name, target, amp=False)
    runs = []
    for name in names:
        stderr().print(f"[bold]bench-backend[/]: {name} on {scan}")
        runs.append(
            benchmark_ops(
                name, scan, voxel_size=voxel_size, threads=threads, repeats=repeats, warmup=warmup,
                dtypes=tuple(d.strip() for d in dtypes.split(",") if d.strip()), ops=wanted_ops,
                device=str(target), progress=True,
            )
        )
    if as_json:
        if len(runs) == 1:
            run = dict(runs[0])
            emit_json(run.pop("schema"), run)
        else:
            emit_json("lidarseg.bench-ops/1", {"runs": runs})
        return
    for run in runs:
        stdout().print(render_ops_table(run))
