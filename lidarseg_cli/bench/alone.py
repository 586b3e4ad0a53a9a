"""Time one backend at one precision alone in its process — the state a training run is in.

    python -m lidarseg_cli.bench.alone --backend native [--amp] [--model minkunet-34-w32] [--scan S.bin]

This is also the child of ``lidarseg bench-backend`` (model mode, ``--isolate``, the default), which
runs every backend and precision through it, one process each. Keeping several models in one
process is not what training does: on this project's VM the heap churn of the other models made a
native float32 MinkUNet-34-W32 step take 10–13 s with 6–8 s of kernel time, against 6.5 s alone
(``docs/benchmarks.md``).

The model is the preset's, with native's seeded weights loaded into the backend's copy (so the
logits can be compared across backends). It infers once for the parity logits (``--logits``), then
times ``--repeats`` training steps (forward, loss, backward, AdamW) and inference passes after
``--warmup`` untimed ones, with the peak memory of the first; the ``torch.mm`` ceiling of the
precision is measured before and after. Prints one JSON document (``lidarseg.bench-alone/1``, or to
``--out``): medians with min–max, kernel time and minor page faults per step, the GEMM floor and the
fraction of it reached.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from lidarseg_cli.bench.models import (
    DEFAULT_PRESET,
    Runner,
    amp_dtype_of,
    build_bench_model,
    floor_of,
    forward_gemm_flops,
    load_scan,
    peak_memory,
    summarize_times,
)
from lidarseg_cli.bench.ops import cpu_model, matmul_ceiling, sync_of
from lidarseg_cli.engine import allocator
from lidarseg_cli.engine.optim import adamw
from lidarseg_cli.models.api import capabilities_of
from lidarseg_cli.plugins import PluginRegistry

SCHEMA = "lidarseg.bench-alone/1"
PROGRESS_PREFIX = "lidarseg-bench-progress: "
"""Lines of stderr that start with this are progress messages (``--progress``) for the parent."""


def run(
    backend: str,
    amp: bool,
    preset: str = DEFAULT_PRESET,
    scan: Path | None = None,
    voxel_size: float | None = None,
    repeats: int = 3,
    threads: int = 2,
    *,
    warmup: int = 1,
    device: str = "cpu",
    lr: float = 1e-3,
    logits: Path | None = None,
    progress: Callable[[str], None] | None = None,
    allocator_policy: str | None = None,
) -> dict[str, Any]:
    """The measurement as a JSON-serialisable dict (schema ``lidarseg.bench-alone/1``).

    ``logits``: where to save the float32 logits of the first inference (``torch.save``), before
    any training step changed the weights. ``allocator_policy``: what
    :func:`~lidarseg_cli.engine.allocator.keep_freed_memory` returned in this process, recorded
    (``None``: not known here).
    """
    say = progress or (lambda _msg: None)
    torch.set_num_threads(threads)
    dev = torch.device(device)
    sync = sync_of(dev)
    registry = PluginRegistry()  # one per run
    sparse_backend = registry.load("backends", backend)
    reference, info = build_bench_model(preset, voxel_size, registry=registry)  # native, seeded
    model = build_bench_model(preset, voxel_size, backend=sparse_backend, registry=registry)[0]
    model.load_state_dict(reference.state_dict())
    model = model.to(dev)
    reference = reference.to(dev)
    batch, scan_name = load_scan(scan, dev, num_classes=info["num_classes"])
    hooks = capabilities_of(reference).require_voxel_profile(f"{info['family']} ({preset})")
    num_voxels = int(hooks.voxelize(batch).coords.shape[0])
    say("GEMM FLOPs from native's kernel maps")
    flops = forward_gemm_flops(reference, batch)
    del reference
    dtype = amp_dtype_of(dev) if amp else None
    precision = "float32" if dtype is None else str(dtype).removeprefix("torch.")
    say("matmul ceiling (before)")
    ceilings = [matmul_ceiling(getattr(torch, precision), dev)]
    runner = Runner(backend, sparse_backend, model, adamw(model.parameters(), lr=lr), dtype, dev)
    say("parity logits")
    first = runner.infer_step(batch).float()
    sync()
    if logits is not None:
        torch.save(first.cpu(), logits)
    del first
    result: dict[str, Any] = {}
    memory: dict[str, dict[str, float | None]] = {}
    steps_of: dict[str, Callable[[], Any]] = {
        "train": lambda: runner.train_step(batch),
        "infer": lambda: runner.infer_step(batch),
    }
    for kind, step in steps_of.items():
        say(f"{kind} warm-up")  # one untimed run whatever ``warmup`` says (bench-backend's rule): its peak memory
        memory[kind] = {}
        with peak_memory(dev, memory[kind]):
            step()
            sync()
        for _ in range(warmup - 1):
            step()
        sync()
        times, sys_s, faults = [], [], []
        for rep in range(repeats):
            say(f"{kind} run {rep + 1}/{repeats}")
            before = resource.getrusage(resource.RUSAGE_SELF)
            start = time.perf_counter()
            step()
            sync()
            times.append(time.perf_counter() - start)
            after = resource.getrusage(resource.RUSAGE_SELF)
            sys_s.append(after.ru_stime - before.ru_stime)
            faults.append(after.ru_minflt - before.ru_minflt)
        result[kind] = {
            **summarize_times(times),
            "kernel_s_median": statistics.median(sys_s),
            "minor_faults_median": statistics.median(faults),
        }
    say("matmul ceiling (after)")
    ceilings.append(matmul_ceiling(getattr(torch, precision), dev))
    floor = floor_of(
        flops["conv"] + flops["linear"], max(ceilings), result["train"]["median_s"], result["infer"]["median_s"]
    )
    return {
        "schema": SCHEMA,
        "backend": backend,
        "precision": precision if dtype is None else f"amp-{precision}",
        "model": info,
        "scan": {"name": scan_name, "points": int(batch.points.shape[0]), "voxels": num_voxels},
        "threads": threads,
        "device": str(dev),
        "warmup": warmup,
        "cpu": cpu_model(),
        "torch": torch.__version__,
        "allocator": allocator_policy,
        "gemm_flops": flops,
        "matmul_ceiling_gflops": {"before": ceilings[0], "after": ceilings[1], "used": max(ceilings)},
        **result,
        "memory": memory,
        "floor": floor,
    }


def _progress_to_stderr(msg: str) -> None:
    sys.stderr.write(f"{PROGRESS_PREFIX}{msg}\n")
    sys.stderr.flush()


def main(argv: list[str] | None = None) -> None:
    policy = allocator.keep_freed_memory()  # what a training run does (``lidarseg`` applies it at start)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--backend", default="native")
    parser.add_argument("--amp", action="store_true", help="autocast (bfloat16 on CPU, float16 on CUDA)")
    parser.add_argument("--model", default=DEFAULT_PRESET, help="preset whose model is timed")
    parser.add_argument("--scan", type=Path, default=None, help="SemanticKITTI .bin (default: the built-in scan)")
    parser.add_argument("--voxel-size", type=float, default=None)
    parser.add_argument("--repeats", "--steps", dest="repeats", type=int, default=3, help="timed runs per figure")
    parser.add_argument("--warmup", type=int, default=1, help="untimed runs before timing")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--lr", type=float, default=1e-3, help="AdamW learning rate of the training steps")
    parser.add_argument("--logits", type=Path, default=None, help="save the parity logits here (torch.save)")
    parser.add_argument("--out", type=Path, default=None, help="write the JSON here instead of stdout")
    parser.add_argument("--progress", action="store_true", help=f"progress lines on stderr ({PROGRESS_PREFIX!r})")
    args = parser.parse_args(argv)
    doc = run(
        args.backend,
        args.amp,
        args.model,
        args.scan,
        args.voxel_size,
        args.repeats,
        args.threads,
        warmup=args.warmup,
        device=args.device,
        lr=args.lr,
        logits=args.logits,
        progress=_progress_to_stderr if args.progress else None,
        allocator_policy=policy,
    )
    text = json.dumps(doc) + "\n"
    if args.out is not None:
        args.out.write_text(text)
    else:
        sys.stdout.write(text)


if __name__ == "__main__":
    main()
