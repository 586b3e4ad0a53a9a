"""Time one backend at one precision alone in its process — the state a training run is in.

    python -m lidarseg_cli.bench.alone --backend native [--amp] [--model minkunet-34-w32] [--scan S.bin]

``lidarseg bench-backend`` keeps several models in one process and interleaves their steps, which is
fair under load but not what training does: on this project's VM the heap churn of the other models
made a native float32 MinkUNet-34-W32 step take 10–13 s with 6–8 s of kernel time, against 6.5 s
alone (``docs/benchmarks.md``). This script builds the same model with the same seeded weights,
times ``steps`` training steps (forward, loss, backward, AdamW) and inference passes after one
warm-up each, measures the ``torch.mm`` ceiling of the precision before and after, and prints one
JSON line: medians with min–max, kernel time and minor page faults per step, the GEMM floor and the
fraction of it reached. Not a test: a measurement for the docs.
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
    summarize_times,
)
from lidarseg_cli.bench.ops import cpu_model, matmul_ceiling
from lidarseg_cli.plugins import PluginRegistry


def run(
    backend: str, amp: bool, preset: str, scan: Path | None, voxel_size: float | None, steps: int, threads: int
) -> dict[str, Any]:
    """The measurement as a JSON-serialisable dict (schema ``lidarseg.bench-alone/1``)."""
    torch.set_num_threads(threads)
    device = torch.device("cpu")
    registry = PluginRegistry()  # one per run
    sparse_backend = registry.load("backends", backend)
    model, info = build_bench_model(preset, voxel_size, backend=sparse_backend, registry=registry)
    batch, scan_name = load_scan(scan, device, num_classes=info["num_classes"])
    dtype = amp_dtype_of(device) if amp else None
    precision = "float32" if dtype is None else str(dtype).removeprefix("torch.")
    flops = forward_gemm_flops(build_bench_model(preset, voxel_size, registry=registry)[0], batch)  # native maps
    ceilings = [matmul_ceiling(getattr(torch, precision), device)]
    runner = Runner(backend, sparse_backend, model, torch.optim.AdamW(model.parameters(), lr=1e-3), dtype, device)
    result: dict[str, Any] = {}
    steps_of: dict[str, Callable[[], Any]] = {
        "train": lambda: runner.train_step(batch),
        "infer": lambda: runner.infer_step(batch),
    }
    for kind, step in steps_of.items():
        step()  # warm-up
        times, sys_s, faults = [], [], []
        for _ in range(steps):
            before = resource.getrusage(resource.RUSAGE_SELF)
            start = time.perf_counter()
            step()
            times.append(time.perf_counter() - start)
            after = resource.getrusage(resource.RUSAGE_SELF)
            sys_s.append(after.ru_stime - before.ru_stime)
            faults.append(after.ru_minflt - before.ru_minflt)
        result[kind] = {
            **summarize_times(times),
            "kernel_s_median": statistics.median(sys_s),
            "minor_faults_median": statistics.median(faults),
        }
    ceilings.append(matmul_ceiling(getattr(torch, precision), device))
    floor = floor_of(
        flops["conv"] + flops["linear"], max(ceilings), result["train"]["median_s"], result["infer"]["median_s"]
    )
    return {
        "schema": "lidarseg.bench-alone/1",
        "backend": backend,
        "precision": precision if dtype is None else f"amp-{precision}",
        "model": info,
        "scan": {"name": scan_name, "points": int(batch.points.shape[0])},
        "threads": threads,
        "cpu": cpu_model(),
        "torch": torch.__version__,
        "matmul_ceiling_gflops": {"before": ceilings[0], "after": ceilings[1], "used": max(ceilings)},
        **result,
        "floor": floor,
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--backend", default="native")
    parser.add_argument("--amp", action="store_true", help="bfloat16 autocast instead of float32")
    parser.add_argument("--model", default=DEFAULT_PRESET, help="preset whose model is timed")
    parser.add_argument("--scan", type=Path, default=None, help="SemanticKITTI .bin (default: the built-in scan)")
    parser.add_argument("--voxel-size", type=float, default=None)
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    doc = run(args.backend, args.amp, args.model, args.scan, args.voxel_size, args.steps, args.threads)
    json.dump(doc, sys.stdout)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
