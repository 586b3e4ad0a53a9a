"""``lidarseg bench-backend``: compare sparse backends on a whole model (default) or per op (``--ops``)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from lidarseg_cli.cli.options import JsonOption
from lidarseg_cli.cli.output import emit_json, stdout
from lidarseg_cli.errors import UsageError

if TYPE_CHECKING:
    from lidarseg_cli.plugins import PluginRegistry

OPS_HELP = "subm_k3, down_k2s2, up_k2s2, down_k3s2p1"


def bench_backend(
    ctx: typer.Context,
    backends: Annotated[
        list[str] | None,
        typer.Option("--backend", "-b", help="Backend to time (repeatable; default: every installed one)."),
    ] = None,
    all_backends: Annotated[bool, typer.Option("--all", help="Every installed backend (the default).")] = False,
    model: Annotated[
        str, typer.Option("--model", help="Preset whose model is timed (model mode).")
    ] = "minkunet-34-w32",
    scan: Annotated[
        Path | None,
        typer.Option(
            "--scan",
            help="Scan to time on (.bin, SemanticKITTI format); default: the built-in synthetic 64-beam scan, "
            "sized like SemanticKITTI 00/000000.",
        ),
    ] = None,
    voxel_size: Annotated[
        float | None, typer.Option("--voxel-size", help="Voxel edge in metres (default: the preset's / 0.05).")
    ] = None,
    amp: Annotated[bool, typer.Option("--amp", help="Also time autocast (bfloat16 on CPU, float16 on CUDA).")] = False,
    plot: Annotated[Path | None, typer.Option("--plot", help="Write a bar chart PNG (model mode).")] = None,
    ops: Annotated[
        str | None, typer.Option("--ops", help=f"Per-op mode with these comma-separated ops: {OPS_HELP}.")
    ] = None,
    dtypes: Annotated[str, typer.Option("--dtypes", help="Per-op mode: float32, bfloat16, float16.")] = (
        "float32,bfloat16"
    ),
    threads: Annotated[int, typer.Option("--threads", min=1, help="CPU threads (torch.set_num_threads).")] = 2,
    repeats: Annotated[int, typer.Option("--repeats", min=1, help="Timed runs per figure (median reported).")] = 3,
    warmup: Annotated[int, typer.Option("--warmup", min=0, help="Untimed runs before timing.")] = 1,
    device: Annotated[str, typer.Option("--device", help="cpu, cuda or cuda:N.")] = "cpu",
    isolate: Annotated[
        bool,
        typer.Option(
            "--isolate/--interleave",
            help="Model mode: run every backend and precision in a process of its own, one after the other, "
            "as a training run is (default); or keep all models in this process and interleave their runs, "
            "which spreads load from other jobs evenly but lets the models' heaps slow each other down.",
        ),
    ] = True,
    as_json: JsonOption = False,
) -> None:
    """Compare sparse backends on one real scan with the same weights.

    Model mode (default): for every installed backend (or each --backend), the --model preset's
    model with native's weights: availability and reason, logit parity with native (max abs and
    relative error), training iterations/s (forward, backward, AdamW step), inference scans/s and
    peak memory (RSS on CPU, allocated on CUDA), float32 and with --amp the autocast dtype; median
    of --repeats after --warmup with the spread; the GEMM floor of the step against the matmul
    ceiling measured in the same run. Each backend and precision runs in its own process, float32
    first (--interleave: all in this one). JSON: lidarseg.bench/1.

    Per-op mode (--ops LIST): kernel-map build, forward and forward+backward per op and channel
    width, GFLOP/s against the machine's matmul ceiling. JSON: lidarseg.bench-ops/1.
    """
    from lidarseg_cli.cli.commands import command_registry
    from lidarseg_cli.engine.device import resolve_device

    registry = command_registry(ctx)
    target = resolve_device(device)
    names = list(backends or [])
    if all_backends and names:
        raise UsageError("--all and --backend exclude each other", hint="drop one of them")
    if ops is not None:
        _per_op(
            names, all_backends, ops, scan, voxel_size or 0.05, dtypes, threads, repeats, warmup, target, as_json,
            registry=registry,
        )  # fmt: skip
        return
    from lidarseg_cli.bench.models import benchmark_models, plot_models, render_models_table
    from lidarseg_cli.cli.output import stderr

    for name in names:  # a backend asked for by name must be installed (--all reports unusable ones)
        registry.record("backends", name)

    console = stderr()
    result = benchmark_models(
        names or None,
        preset=model,
        scan=scan,
        voxel_size=voxel_size,
        threads=threads,
        repeats=repeats,
        warmup=warmup,
        amp=amp,
        device=str(target),
        isolate=isolate,
        progress=lambda msg: console.print(f"[dim]{msg}[/]"),
        registry=registry,
    )
    if plot is not None:
        plot_models(result, plot)
        console.print(f"bar chart written to {plot}")
    if as_json:
        emit_json("lidarseg.bench/1", result)
        return
    stdout().print(render_models_table(result))


def _per_op(
    names: list[str],
    all_backends: bool,
    ops: str,
    scan: Path | None,
    voxel_size: float,
    dtypes: str,
    threads: int,
    repeats: int,
    warmup: int,
    target: object,
    as_json: bool,
    *,
    registry: PluginRegistry,
) -> None:
    from lidarseg_cli.bench.ops import OPS, benchmark_ops, render_ops_table
    from lidarseg_cli.cli.output import stderr
    from lidarseg_cli.engine.device import load_backend

    if all_backends:
        names = registry.names("backends")
    names = names or ["native"]
    wanted = tuple(o.strip() for o in ops.split(",") if o.strip()) or tuple(OPS)
    unknown = [o for o in wanted if o not in OPS]
    if unknown:
        raise UsageError(f"unknown op(s) {', '.join(unknown)}", hint=f"choose from {OPS_HELP}")
    for name in names:  # refuse unusable backends before any timing starts
        load_backend(name, target, amp=False, registry=registry)  # type: ignore[arg-type]
    runs = []
    for name in names:
        stderr().print(f"[bold]bench-backend[/]: {name} on {scan or 'the built-in scan'}")
        runs.append(
            benchmark_ops(
                name,
                scan,
                voxel_size=voxel_size,
                threads=threads,
                repeats=repeats,
                warmup=warmup,
                dtypes=tuple(d.strip() for d in dtypes.split(",") if d.strip()),
                ops=wanted,
                device=str(target),
                progress=True,
                registry=registry,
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
