"""Per-operation benchmark of a sparse backend on one scan (``lidarseg bench-backend --ops``).

Voxelizes one scan (a SemanticKITTI ``.bin``, default: the built-in synthetic scan of
:mod:`lidarseg_cli.bench.scan`), then times for every op and channel width: the kernel-map build,
the forward and forward+backward passes (median and inter-quartile spread), and the achieved
GFLOP/s (``2 × pairs × C_in × C_out`` per pass, three passes' worth for forward+backward) as a
fraction of the machine's ``torch.mm`` ceiling measured in the same run. Low-precision dtypes run
under ``torch.autocast`` with float32 parameters, as training does.
"""

from __future__ import annotations

import dataclasses
import json
import math
import platform
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from contextlib import nullcontext
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lidarseg_cli.backends.base import BackendBase, SparseBackend, SparseCache, SparseTensor
from lidarseg_cli.errors import BackendError
from lidarseg_cli.plugins import PluginRegistry

SCHEMA = "lidarseg.bench-ops/1"
WIDTHS: tuple[tuple[int, int], ...] = ((4, 32), (32, 32), (64, 64), (128, 128))
OPS: dict[str, dict[str, Any]] = {
    "subm_k3": {"kernel_size": (3, 3, 3), "stride": (1, 1, 1), "padding": (0, 0, 0), "transposed": False},
    "down_k2s2": {"kernel_size": (2, 2, 2), "stride": (2, 2, 2), "padding": (0, 0, 0), "transposed": False},
    "up_k2s2": {"kernel_size": (2, 2, 2), "stride": (2, 2, 2), "padding": (0, 0, 0), "transposed": True},
    "down_k3s2p1": {"kernel_size": (3, 3, 3), "stride": (2, 2, 2), "padding": (1, 1, 1), "transposed": False},
}


def load_backend(name: str, *, registry: PluginRegistry) -> SparseBackend:
    """The backend registered under ``name`` in the ``lidarseg.backends`` entry-point group."""
    return registry.load("backends", name)  # type: ignore[no-any-return]


def cpu_model() -> str:
    """The CPU model name from /proc/cpuinfo (platform.processor() as a fallback) for benchmark documents."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _timeit(fn: Callable[[], Any], repeats: int, warmup: int, sync: Callable[[], None]) -> dict[str, float]:
    for _ in range(warmup):
        fn()
    sync()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        sync()
        times.append(time.perf_counter() - start)
    q = np.percentile(times, [25, 75]) if len(times) > 1 else [times[0], times[0]]
    return {"median_ms": 1e3 * statistics.median(times), "iqr_ms": 1e3 * float(q[1] - q[0]), "min_ms": 1e3 * min(times)}


def matmul_ceiling(dtype: torch.dtype, device: torch.device, size: int = 2048, repeats: int = 5) -> float:
    """GFLOP/s of a square ``torch.mm`` in ``dtype`` (the machine's practical GEMM ceiling)."""
    a = torch.randn(size, size, device=device).to(dtype)
    b = torch.randn(size, size, device=device).to(dtype)
    t = _timeit(lambda: torch.mm(a, b), repeats, 2, sync_of(device))
    return 2 * size**3 / (t["median_ms"] * 1e-3) / 1e9


def sync_of(device: torch.device) -> Callable[[], None]:
    """A function that waits for ``device`` (CUDA) or does nothing (CPU), for timing."""
    return (lambda: torch.cuda.synchronize(device)) if device.type == "cuda" else (lambda: None)


def _num_pairs(be: SparseBackend, x: SparseTensor, spec: dict[str, Any]) -> int | None:
    if not be.capabilities().kernel_maps:
        return None
    km = be.kernel_map(x, spec["kernel_size"], spec["stride"], spec["padding"], spec["transposed"])[0]  # type: ignore[attr-defined]
    return int(km.num_pairs)


def benchmark_ops(
    backend_name: str = "native",
    scan: Path | None = None,
    voxel_size: float = 0.05,
    threads: int = 2,
    repeats: int = 5,
    warmup: int = 2,
    dtypes: Sequence[str] = ("float32", "bfloat16"),
    widths: Sequence[tuple[int, int]] = WIDTHS,
    ops: Sequence[str] = tuple(OPS),
    device: str = "cpu",
    progress: bool = False,
    *,
    registry: PluginRegistry,
) -> dict[str, Any]:
    """Run the per-op benchmark and return a JSON-serialisable result (schema ``lidarseg.bench-ops/1``)."""
    from lidarseg_cli.backends.points import voxelize
    from lidarseg_cli.bench.scan import bench_scan

    be = load_backend(backend_name, registry=registry)
    source = bench_scan(scan)
    torch.set_num_threads(threads)
    dev = torch.device(device)
    sync = sync_of(dev)
    points = torch.from_numpy(source.points).to(dev)
    vox = voxelize(points, voxel_size)
    t_vox = _timeit(lambda: voxelize(points, voxel_size), repeats, 1, sync)
    ceilings = {name: matmul_ceiling(getattr(torch, name), dev) for name in dict.fromkeys(("float32", *dtypes))}
    rows: list[dict[str, Any]] = []
    unknown = [o for o in ops if o not in OPS]
    if unknown:
        raise BackendError(f"unknown benchmark op(s) {unknown}", hint=f"choose from {list(OPS)}")
    jobs = [(op, cin, cout, dt) for op in ops for cin, cout in widths for dt in dtypes]
    bar: Any = None
    if progress:
        from rich.console import Console
        from rich.progress import Progress

        bar = Progress(console=Console(stderr=True), transient=True)
        bar.start()
        task = bar.add_task("bench-ops", total=len(jobs))
    try:
        for op, cin, cout, dt in jobs:
            rows.append(_bench_one(be, vox.coords, op, cin, cout, dt, dev, repeats, warmup, sync, ceilings))
            if bar is not None:
                bar.advance(task)
    finally:
        if bar is not None:
            bar.stop()
    if isinstance(be, BackendBase):
        be.release_memory()
    return {
        "schema": SCHEMA,
        "backend": be.name,
        "scan": source.name,
        "points": int(points.shape[0]),
        "voxels": vox.num_voxels,
        "voxel_size": voxel_size,
        "voxelize_ms": t_vox["median_ms"],
        "repeats": repeats,
        "warmup": warmup,
        "machine": {
            "torch": torch.__version__,
            "python": platform.python_version(),
            "threads": torch.get_num_threads(),
            "cpu": cpu_model(),
            "device": str(dev) if dev.type != "cuda" else torch.cuda.get_device_name(dev),
        },
        "matmul_ceiling_gflops": ceilings,
        "ops": rows,
    }


def _bench_one(
    be: SparseBackend,
    coords: torch.Tensor,
    op: str,
    cin: int,
    cout: int,
    dtype: str,
    dev: torch.device,
    repeats: int,
    warmup: int,
    sync: Callable[[], None],
    ceilings: dict[str, float],
) -> dict[str, Any]:
    spec = OPS[op]
    maps = be.capabilities().kernel_maps
    gen = torch.Generator(device=dev).manual_seed(0)
    volume = math.prod(spec["kernel_size"])
    autocast = dtype != "float32"
    ctx = (lambda: torch.autocast(dev.type, dtype=getattr(torch, dtype))) if autocast else nullcontext

    def fresh_input(channels: int) -> SparseTensor:
        return be.sparse_tensor(coords, torch.randn(coords.shape[0], channels, generator=gen, device=dev))

    base = fresh_input(cin)
    if spec["transposed"]:  # the input is the coarse level produced by the matching strided conv
        down = dict(spec, transposed=False)
        w_down = torch.randn(volume, cin, cin, generator=gen, device=dev)
        coarse = be.conv3d(base, w_down, None, **down)
        x = coarse.replace(torch.randn(coarse.num_sites, cin, generator=gen, device=dev))
    else:
        x = base
    weight = (torch.randn(volume, cin, cout, generator=gen, device=dev) / math.sqrt(volume * cin)).requires_grad_()

    def build() -> None:
        if spec["transposed"]:
            # a forced rebuild of the map from the finer level (in a model the encoder's map is
            # reused: 0 ms); the strided conv that made the coarse level is set-up, not timed
            fresh = dataclasses.replace(x, cache=SparseCache(coords={(1, 1, 1): coords, x.stride: x.coords}))
        else:
            fresh = be.sparse_tensor(coords, base.feats)
        if maps:  # native: time the map alone
            be.kernel_map(fresh, spec["kernel_size"], spec["stride"], spec["padding"], spec["transposed"])  # type: ignore[attr-defined]
        else:  # any backend: a conv with one output channel, dominated by its map
            be.conv3d(fresh, weight.detach()[:, :, :1].contiguous(), None, **spec)

    def forward() -> None:
        with torch.no_grad(), ctx():
            be.conv3d(x, weight, None, **spec)

    feats = x.feats.clone().requires_grad_()
    xg = x.replace(feats)
    out_sites = be.conv3d(x, weight.detach(), None, **spec).num_sites
    grad = torch.randn(out_sites, cout, generator=gen, device=dev)

    def train() -> None:
        with ctx():
            y = be.conv3d(xg, weight, None, **spec)
        y.feats.backward(grad.to(y.feats.dtype))
        feats.grad = None
        weight.grad = None

    t_build = _timeit(build, repeats, 1, sync)
    t_fwd = _timeit(forward, repeats, warmup, sync)
    t_train = _timeit(train, repeats, warmup, sync)
    pairs = _num_pairs(be, x, spec)
    row: dict[str, Any] = {
        "op": op,
        "cin": cin,
        "cout": cout,
        "dtype": dtype,
        "sites_in": x.num_sites,
        "sites_out": out_sites,
        "pairs": pairs,
        "map_build_ms": t_build["median_ms"],
        "map_build_iqr_ms": t_build["iqr_ms"],
        "forward_ms": t_fwd["median_ms"],
        "forward_iqr_ms": t_fwd["iqr_ms"],
        "train_ms": t_train["median_ms"],
        "train_iqr_ms": t_train["iqr_ms"],
    }
    if pairs is not None:
        flops = 2.0 * pairs * cin * cout
        row["forward_gflops"] = flops / (t_fwd["median_ms"] * 1e-3) / 1e9
        row["train_gflops"] = 3 * flops / (t_train["median_ms"] * 1e-3) / 1e9
        row["forward_ceiling_fraction"] = row["forward_gflops"] / ceilings[dtype]
        row["train_ceiling_fraction"] = row["train_gflops"] / ceilings[dtype]
    return row


def render_ops_table(result: dict[str, Any]) -> Any:
    """A :class:`rich.table.Table` of a :func:`benchmark_ops` result."""
    from rich.table import Table

    m = result["machine"]
    ceil = ", ".join(f"{k} {v:,.0f}" for k, v in result["matmul_ceiling_gflops"].items())
    table = Table(
        title=f"{result['backend']} ops · {result['voxels']:,} voxels · {m['cpu']} · {m['threads']} threads · "
        f"torch {m['torch']} · mm ceiling GFLOP/s: {ceil}"
    )
    for col in (
        "op",
        "C_in→C_out",
        "dtype",
        "pairs",
        "map ms",
        "fwd ms (±IQR)",
        "fwd+bwd ms (±IQR)",
        "fwd GFLOP/s",
        "fwd+bwd GFLOP/s",
        "% ceiling",
    ):
        table.add_column(col, justify="left" if col in ("op", "dtype") else "right")
    for r in result["ops"]:
        frac = r.get("train_ceiling_fraction")
        table.add_row(
            r["op"],
            f"{r['cin']}→{r['cout']}",
            r["dtype"],
            f"{r['pairs']:,}" if r["pairs"] else "-",
            f"{r['map_build_ms']:.1f}",
            f"{r['forward_ms']:.1f} ±{r['forward_iqr_ms']:.1f}",
            f"{r['train_ms']:.1f} ±{r['train_iqr_ms']:.1f}",
            f"{r.get('forward_gflops', 0):.0f}",
            f"{r.get('train_gflops', 0):.0f}",
            f"{100 * frac:.0f}%" if frac is not None else "-",
        )
    return table


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m lidarseg_cli.bench.ops [--json] [--repeats N] [--scan PATH] [--ops a,b] [--dtypes a,b]``."""
    import argparse

    from rich.console import Console

    from lidarseg_cli.plugins import PluginRegistry

    parser = argparse.ArgumentParser(prog="python -m lidarseg_cli.bench.ops")
    parser.add_argument("--backend", default="native")
    parser.add_argument("--scan", type=Path, default=None)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--ops", default=",".join(OPS))
    parser.add_argument("--dtypes", default="float32,bfloat16")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    result = benchmark_ops(
        args.backend,
        args.scan,
        threads=args.threads,
        repeats=args.repeats,
        warmup=args.warmup,
        dtypes=tuple(args.dtypes.split(",")),
        ops=tuple(args.ops.split(",")),
        progress=True,
        registry=PluginRegistry(),
    )
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        Console().print(render_ops_table(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
