"""Model-level benchmark of every sparse backend (``lidarseg bench-backend [--all]``).

One real scan, one model (a preset's, default MinkUNet-34-W32) with one set of weights, copied into
every backend's run. Per backend and precision (float32, and bfloat16/float16 autocast with
``amp=True`` where the backend supports it): availability and the reason, parity of the logits with
native (max abs and relative error), training iterations/s (forward, loss, backward, AdamW step),
inference scans/s and the peak memory (resident set size on CPU, read from ``/proc/self/status``
after resetting the high-water mark; ``max_memory_allocated`` on CUDA). Timings are the median of
``repeats`` runs after ``warmup`` with the inter-quartile spread. By default every backend and
precision runs in a process of its own (``python -m lidarseg_cli.bench.alone``), float32 first, as
a training run does; with ``isolate=False`` all models share this process and their runs are
*interleaved* (run 1 of every backend, then run 2, ...) so that load from other jobs hits all of them
alike, precisions one after the other, float32 first (:func:`precision_groups`).

The floor: the GEMM FLOPs of one forward are counted from this scan's kernel-map pairs
(``2 × pairs × C_in × C_out`` per sparse conv, the centre identity included, plus the per-site
linear layers); a training step is three times that (forward, input and weight gradients). The
``torch.mm`` ceiling of each precision is measured in the same run (before and after the timed
runs, in every process when isolated; the highest counts), so ``floor_s = FLOPs / ceiling`` and
``fraction = floor_s / median``.

The voxel cap of training presets is not applied: every backend sees the same voxels.
"""

from __future__ import annotations

import collections
import contextlib
import copy
import json
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lidarseg_cli.bench.ops import cpu_model, matmul_ceiling, sync_of
from lidarseg_cli.engine import allocator
from lidarseg_cli.engine.optim import adamw
from lidarseg_cli.models.api import capabilities_of
from lidarseg_cli.models.losses import supervised_loss
from lidarseg_cli.plugins import PluginRegistry

SCHEMA = "lidarseg.bench/1"
DEFAULT_PRESET = "minkunet-34-w32"


# -- memory ------------------------------------------------------------------------------------
def _status_kb(field_name: str) -> int | None:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field_name + ":"):
                return int(line.split()[1])
    except (OSError, ValueError):
        pass
    return None


@contextlib.contextmanager
def peak_memory(device: torch.device, out: dict[str, float | None]) -> Iterator[None]:
    """Measure the peak memory of the block into ``out`` (MiB): RSS on CPU, allocated on CUDA.

    On CPU the kernel's RSS high-water mark is reset first (``/proc/self/clear_refs``), so the peak
    is that of this block, on top of what the process already held (``rss_before_mb``).
    """
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)
        before = torch.cuda.memory_allocated(device)
        yield
        torch.cuda.synchronize(device)
        out["peak_mb"] = torch.cuda.max_memory_allocated(device) / 2**20
        out["before_mb"] = before / 2**20
        out["kind"] = "cuda_max_allocated"  # type: ignore[assignment]
        return
    allocator.return_freed_memory()
    with contextlib.suppress(OSError), open("/proc/self/clear_refs", "w") as fh:
        fh.write("5")
    before = _status_kb("VmRSS")
    yield
    peak = _status_kb("VmHWM")
    out["peak_mb"] = None if peak is None else peak / 1024
    out["before_mb"] = None if before is None else before / 1024
    out["kind"] = "cpu_rss_hwm"  # type: ignore[assignment]


# -- the floor ---------------------------------------------------------------------------------
def forward_gemm_flops(model: torch.nn.Module, batch: Any) -> dict[str, int]:
    """GEMM FLOPs of one forward of ``model`` on ``batch``: ``{"conv": ..., "linear": ...}``.

    Sparse convs count ``2 × pairs × C_in × C_out`` with the pairs of native's kernel map on the
    layer's input (pairs are semantics, the same for every backend); ``Linear`` layers count
    ``2 × rows × in × out``. One no-grad forward with hooks.
    """
    from lidarseg_cli.backends import nn as snn
    from lidarseg_cli.backends.base import SparseTensor
    from lidarseg_cli.backends.native import backend as native

    flops = {"conv": 0, "linear": 0}

    def hook(module: torch.nn.Module, args: tuple[Any, ...]) -> None:
        x = args[0]
        if isinstance(module, snn.Conv3d) and isinstance(x, SparseTensor):
            km = native.kernel_map(x, module.kernel_size, module.stride, module.padding, module.transposed)[0]
            flops["conv"] += 2 * int(km.num_pairs) * module.in_channels * module.out_channels
        elif isinstance(module, torch.nn.Linear):
            feats = x.feats if isinstance(x, SparseTensor) else x
            flops["linear"] += 2 * int(feats.numel() // feats.shape[-1]) * module.in_features * module.out_features

    handles = [
        m.register_forward_pre_hook(hook) for m in model.modules() if isinstance(m, snn.Conv3d | torch.nn.Linear)
    ]
    try:
        with torch.no_grad():
            model.eval()(batch)
    finally:
        for h in handles:
            h.remove()
    return flops


def floor_of(flops_forward: int, ceiling_gflops: float, train_s: float, infer_s: float) -> dict[str, float]:
    """The floor of a row: GEMM GFLOP of a step and a scan, the ceiling, the floor times and fractions reached."""
    train_gflop, infer_gflop = 3 * flops_forward / 1e9, flops_forward / 1e9
    floor_train, floor_infer = train_gflop / ceiling_gflops, infer_gflop / ceiling_gflops
    return {
        "train_gflop": train_gflop,
        "infer_gflop": infer_gflop,
        "ceiling_gflops": ceiling_gflops,
        "train_floor_s": floor_train,
        "infer_floor_s": floor_infer,
        "train_fraction": floor_train / train_s if train_s > 0 else 0.0,
        "infer_fraction": floor_infer / infer_s if infer_s > 0 else 0.0,
    }


# -- timing ------------------------------------------------------------------------------------
def summarize_times(times: list[float]) -> dict[str, float]:
    q = np.percentile(times, [25, 75]) if len(times) > 1 else [times[0], times[0]]
    med = statistics.median(times)
    return {
        "median_s": med,
        "iqr_s": float(q[1] - q[0]),
        "min_s": min(times),
        "max_s": max(times),
        "runs": len(times),
        "per_s": 1.0 / med if med > 0 else float("inf"),
    }


@dataclass
class Runner:
    """One backend's model, optimizer and step functions for one precision (also used by ``bench.alone``)."""

    name: str
    backend: Any
    model: torch.nn.Module
    optimizer: torch.optim.Optimizer
    amp_dtype: torch.dtype | None
    device: torch.device
    times: dict[str, list[float]] = field(default_factory=lambda: {"train": [], "infer": []})

    def _autocast(self) -> Any:
        if self.amp_dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(self.device.type, dtype=self.amp_dtype)

    def train_step(self, batch: Any) -> None:
        self.model.train()
        self.optimizer.zero_grad(set_to_none=True)
        with self._autocast():
            loss = supervised_loss(self.model, batch)
        loss.backward()
        self.optimizer.step()

    def infer_step(self, batch: Any) -> torch.Tensor:
        self.model.eval()
        with torch.no_grad(), self._autocast():
            return self.model(batch)  # type: ignore[no-any-return]


def precision_groups(runners: Sequence[tuple[dict[str, Any], Runner]]) -> list[list[tuple[dict[str, Any], Runner]]]:
    """The runners grouped by precision, float32 first, each group keeping the backends' order.

    Every precision is timed on its own, after the previous one has finished: a float32 training
    step right after a bfloat16 one in the same process ran 8.6–11.2 s instead of 6.4–6.9 s
    (MinkUNet-34-W32, 2 threads; elementwise ops and batch norm 3–10× slower, not explained by
    denormals or page faults alone), while one precision per process — what a training run is —
    never does that. Backends stay interleaved within a precision, which is what the ratios
    between them need.
    """
    groups: dict[torch.dtype | None, list[tuple[dict[str, Any], Runner]]] = {}
    for row, runner in runners:
        groups.setdefault(runner.amp_dtype, []).append((row, runner))
    return [groups[k] for k in sorted(groups, key=lambda d: d is not None)]


def load_scan(scan: Path | None, device: torch.device, seed: int = 0, num_classes: int = 19) -> tuple[Any, str]:
    """The scan (default: the built-in one) as a one-scan :class:`PointBatch` with seeded random labels
    (timing needs no truth), and its name."""
    from lidarseg_cli.bench.scan import bench_scan
    from lidarseg_cli.data.batch import collate

    source = bench_scan(scan)
    labels = np.random.default_rng(seed).integers(0, num_classes, source.points.shape[0])
    return collate([{"points": source.points, "labels": labels}]).to(device), source.name


def build_bench_model(
    preset: str, voxel_size: float | None, seed: int = 0, backend: Any | None = None, *, registry: PluginRegistry
) -> tuple[torch.nn.Module, dict[str, Any]]:
    """The preset's model (no voxel cap) on ``backend`` (a voxel family's option), seeded, and a description of it."""
    from lidarseg_cli.config.presets import resolve
    from lidarseg_cli.engine.build import label_space, model_options
    from lidarseg_cli.models import count_parameters, create_model

    config = resolve(preset, registry=registry).config
    num_classes = label_space(config.dataset, registry=registry).num_classes
    options = model_options(config, backend, registry=registry)
    options.pop("max_voxels", None)
    if voxel_size is not None:
        options["voxel_size"] = voxel_size
    torch.manual_seed(seed)
    model = create_model(
        config.model.family, config.model.variant, num_classes=num_classes, registry=registry, **options
    )
    info = {
        "preset": preset,
        "family": config.model.family,
        "variant": config.model.variant,
        "num_classes": num_classes,
        "voxel_size": options.get("voxel_size"),
        "parameters": count_parameters(model),
    }
    return model, info


def amp_dtype_of(device: torch.device) -> torch.dtype:
    """The autocast dtype ``--amp`` uses on ``device`` (bfloat16 on CPU, float16 on CUDA)."""
    from lidarseg_cli.engine.device import amp_dtype

    return amp_dtype(device)


def _precisions(caps: Any, device: torch.device, amp: bool) -> list[tuple[str, torch.dtype | None, str]]:
    """``(label, autocast dtype, refusal reason)`` per precision to measure."""
    from lidarseg_cli.engine.device import amp_dtype

    out: list[tuple[str, torch.dtype | None, str]] = [("float32", None, "")]
    if amp:
        dtype = amp_dtype(device)
        name = str(dtype).removeprefix("torch.")
        reason = "" if caps.supports(device=device.type, dtype=name) else f"no {name} support on {device.type}"
        out.append((f"amp-{name}", dtype, reason))
    return out


@dataclass
class _Planned:
    """One (backend, precision) of the run: its row of the result, and what runs it."""

    row: dict[str, Any]
    backend: Any
    dtype: torch.dtype | None


def benchmark_models(
    backends: Sequence[str] | None = None,
    preset: str = DEFAULT_PRESET,
    scan: Path | None = None,
    voxel_size: float | None = None,
    threads: int = 2,
    repeats: int = 3,
    warmup: int = 1,
    amp: bool = False,
    device: str = "cpu",
    lr: float = 1e-3,
    progress: Callable[[str], None] | None = None,
    *,
    isolate: bool = True,
    registry: PluginRegistry,
) -> dict[str, Any]:
    """Run the model-level benchmark; returns a JSON-serialisable document body (``lidarseg.bench/1``).

    ``backends=None`` means every backend installed in the ``lidarseg.backends`` group.
    ``isolate``: every backend and precision in a process of its own (``python -m
    lidarseg_cli.bench.alone``), one after the other, float32 first — the state a training run is in.
    Otherwise all models live in this process and their runs are interleaved, which spreads load
    from other jobs evenly over the backends but lets their heaps disturb each other.
    """
    say = progress or (lambda _msg: None)
    dev = torch.device(device)
    torch.set_num_threads(threads)
    names = list(backends) if backends else registry.names("backends")
    names = ["native", *[n for n in names if n != "native"]]  # first: the reference for parity and ratios
    reference, model_info = build_bench_model(preset, voxel_size, registry=registry)
    batch, scan_name = load_scan(scan, dev, num_classes=model_info["num_classes"])
    reference = reference.to(dev)
    hooks = capabilities_of(reference).require_voxel_profile(f"{model_info['family']} ({preset})")
    num_voxels = int(hooks.voxelize(batch).coords.shape[0])

    rows: list[dict[str, Any]] = []
    planned: list[_Planned] = []
    for name in names:
        try:
            backend = registry.load("backends", name)
            caps = backend.capabilities()
        except Exception as exc:  # a broken plugin is reported, not fatal
            rows.append(
                {"backend": name, "precision": "float32", "available": False, "reason": f"{type(exc).__name__}: {exc}"}
            )
            continue
        if not caps.available or not caps.supports(device=dev.type, dtype="float32"):
            reason = caps.reason or f"does not run float32 on {dev.type} (devices: {', '.join(caps.devices)})"
            rows.append({"backend": name, "precision": "float32", "available": False, "reason": reason})
            continue
        for label, dtype, refusal in _precisions(caps, dev, amp):
            row: dict[str, Any] = {"backend": name, "precision": label, "available": not refusal, "reason": refusal}
            rows.append(row)
            if not refusal:
                planned.append(_Planned(row, backend, dtype))

    settings = {"isolated": isolate, "interleaved": not isolate}
    if isolate:
        ceilings, counted = _run_isolated(planned, preset, scan, voxel_size, threads, repeats, warmup, dev, lr, say)
        flops = counted if counted is not None else forward_gemm_flops(reference, batch)  # no process ran
        settings["precisions"] = "one process per backend and precision, float32 first"
    else:
        flops = forward_gemm_flops(reference, batch)
        state = copy.deepcopy(reference.state_dict())
        ceilings = _run_interleaved(planned, state, batch, preset, voxel_size, repeats, warmup, dev, lr, say, registry)
        settings["precisions"] = "timed one after the other, float32 first"
    ceiling = {d: max(v) for d, v in ceilings.items()}
    for row in rows:
        if "train" in row:
            dtype_name = row["precision"].removeprefix("amp-")
            row["floor"] = floor_of(
                flops["conv"] + flops["linear"], ceiling[dtype_name], row["train"]["median_s"], row["infer"]["median_s"]
            )
    base = {r["precision"]: r for r in rows if r["backend"] == "native" and "train" in r}
    native32 = base.get("float32")
    for row in rows:
        if "train" in row and native32 is not None:
            row["native_fp32_speedup_over_this"] = {
                "train": native32["train"]["per_s"] / row["train"]["per_s"],
                "infer": native32["infer"]["per_s"] / row["infer"]["per_s"],
            }
    return {
        "model": model_info,
        "scan": {"name": scan_name, "path": scan_name, "points": int(batch.points.shape[0]), "voxels": num_voxels},
        "settings": {
            "threads": threads,
            "repeats": repeats,
            "warmup": warmup,
            "amp": amp,
            "device": str(dev),
            "optimizer": f"AdamW(lr={lr}, fused where supported)",
            "voxel_cap": None,
            **settings,
        },
        "environment": {
            "torch": torch.__version__,
            "python": platform.python_version(),
            "cpu": cpu_model(),
            "platform": sys.platform,
        },
        "gemm_flops": {
            "forward_conv_gflop": flops["conv"] / 1e9,
            "forward_linear_gflop": flops["linear"] / 1e9,
            "forward_gflop": (flops["conv"] + flops["linear"]) / 1e9,
            "train_gflop": 3 * (flops["conv"] + flops["linear"]) / 1e9,
            "rule": "2 x pairs x C_in x C_out per sparse conv (centre included) + 2 x rows x in x out per Linear; "
            "train = 3 x forward",
        },
        "matmul_ceiling_gflops": {
            d: {"before": v[0], "after": v[-1], "used": max(v), "measurements": len(v)} for d, v in ceilings.items()
        },
        "results": rows,
    }


def _parity(logits: torch.Tensor, reference: torch.Tensor) -> dict[str, Any]:
    diff = (logits - reference).abs()
    scale = float(reference.abs().max())
    return {
        "max_abs": float(diff.max()),
        "max_rel": float(diff.max()) / max(scale, 1e-30),
        "reference": "native float32",
    }


def _run_interleaved(
    planned: Sequence[_Planned],
    state: dict[str, torch.Tensor],
    batch: Any,
    preset: str,
    voxel_size: float | None,
    repeats: int,
    warmup: int,
    dev: torch.device,
    lr: float,
    say: Callable[[str], None],
    registry: PluginRegistry,
) -> dict[str, list[float]]:
    """Every model in this process, runs interleaved per precision; fills the rows, returns the ceilings."""
    sync = sync_of(dev)
    dtypes = sorted({str(p.dtype or torch.float32).removeprefix("torch.") for p in planned})
    say("matmul ceiling (before)")
    ceilings = {d: [matmul_ceiling(getattr(torch, d), dev)] for d in dtypes}
    runners: list[tuple[dict[str, Any], Runner]] = []
    native_logits: torch.Tensor | None = None
    for plan in planned:
        row, name = plan.row, plan.row["backend"]
        model = build_bench_model(preset, voxel_size, backend=plan.backend, registry=registry)[0].to(dev)
        model.load_state_dict(state)
        runner = Runner(name, plan.backend, model, adamw(model.parameters(), lr=lr), plan.dtype, dev)
        say(f"{name} {row['precision']}: parity")
        try:
            logits = runner.infer_step(batch).float()
            sync()
        except Exception as exc:
            row.update(available=False, reason=f"{type(exc).__name__}: {exc}")
            continue
        if name == "native" and plan.dtype is None:
            native_logits = logits
        if native_logits is not None:
            row["parity"] = _parity(logits, native_logits)
        runners.append((row, runner))

    for group in precision_groups(runners):
        for kind in ("infer", "train"):
            step: Callable[[Runner], Any] = (
                (lambda r: r.train_step(batch)) if kind == "train" else (lambda r: r.infer_step(batch))
            )
            for row, runner in group:  # warm-up and peak memory, one backend at a time
                say(f"{runner.name} {row['precision']}: {kind} warm-up")
                mem: dict[str, float | None] = {}
                with peak_memory(dev, mem):
                    step(runner)
                    sync()
                for _ in range(max(0, warmup - 1)):
                    step(runner)
                sync()
                row.setdefault("memory", {})[kind] = mem
            for rep in range(repeats):  # interleaved timed runs
                for row, runner in group:
                    say(f"{runner.name} {row['precision']}: {kind} run {rep + 1}/{repeats}")
                    start = time.perf_counter()
                    step(runner)
                    sync()
                    runner.times[kind].append(time.perf_counter() - start)
            for row, runner in group:
                row[kind] = summarize_times(runner.times[kind])
    say("matmul ceiling (after)")
    for d in dtypes:
        ceilings[d].append(matmul_ceiling(getattr(torch, d), dev))
    return ceilings


def _run_isolated(
    planned: Sequence[_Planned],
    preset: str,
    scan: Path | None,
    voxel_size: float | None,
    threads: int,
    repeats: int,
    warmup: int,
    dev: torch.device,
    lr: float,
    say: Callable[[str], None],
) -> tuple[dict[str, list[float]], dict[str, int] | None]:
    """Every (backend, precision) in a child process (``bench.alone``); fills the rows.

    Returns the ceilings the processes measured and the GEMM FLOPs they counted (every process
    counts the same native kernel-map pairs of the same scan; ``None`` when none ran).
    """
    from lidarseg_cli.bench.alone import PROGRESS_PREFIX

    ceilings: dict[str, list[float]] = {}
    flops: dict[str, int] | None = None
    native_logits: torch.Tensor | None = None
    order = sorted(planned, key=lambda p: p.dtype is not None)  # float32 first, backends' order kept
    with tempfile.TemporaryDirectory(prefix="lidarseg-bench-") as tmp:
        for i, plan in enumerate(order):
            row, name = plan.row, plan.row["backend"]
            out, logits_path = Path(tmp) / f"{i}.json", Path(tmp) / f"{i}.pt"
            cmd = [sys.executable, "-m", "lidarseg_cli.bench.alone", "--backend", name, "--model", preset]
            cmd += ["--threads", str(threads), "--repeats", str(repeats), "--warmup", str(warmup)]
            cmd += ["--device", str(dev), "--lr", repr(lr), "--out", str(out), "--logits", str(logits_path)]
            cmd += ["--progress"] + (["--amp"] if plan.dtype is not None else [])
            cmd += (["--scan", str(scan)] if scan is not None else []) + (
                ["--voxel-size", repr(voxel_size)] if voxel_size is not None else []
            )
            say(f"{name} {row['precision']}: own process")
            tail: collections.deque[str] = collections.deque(maxlen=8)
            proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
            assert proc.stderr is not None
            for line in proc.stderr:
                if line.startswith(PROGRESS_PREFIX):
                    say(f"{name} {row['precision']}: {line[len(PROGRESS_PREFIX) :].strip()}")
                elif line.strip():
                    tail.append(line.strip())
            code = proc.wait()
            if code != 0 or not out.is_file():
                last = tail[-1] if tail else "no message"
                how = f"signal {-code}" if code < 0 else f"exit status {code}"
                row.update(available=False, reason=f"its benchmark process ended with {how}: {last}")
                continue
            doc = json.loads(out.read_text())
            flops = flops or doc["gemm_flops"]
            logits = torch.load(logits_path, weights_only=True)
            if name == "native" and plan.dtype is None:
                native_logits = logits
            if native_logits is not None:
                row["parity"] = _parity(logits, native_logits)
            row["train"], row["infer"], row["memory"] = doc["train"], doc["infer"], doc["memory"]
            row["matmul_ceiling_gflops"] = doc["matmul_ceiling_gflops"]
            row["allocator"] = doc["allocator"]  # engine.allocator's policy in that process
            dtype_name = doc["precision"].removeprefix("amp-")
            ceilings.setdefault(dtype_name, []).extend(
                [doc["matmul_ceiling_gflops"]["before"], doc["matmul_ceiling_gflops"]["after"]]
            )
    return ceilings, flops


# -- presentation ------------------------------------------------------------------------------
def _fmt_rate(stat: dict[str, float] | None) -> str:
    if not stat:
        return "-"
    iqr_rate = stat["iqr_s"] / stat["median_s"] * stat["per_s"] if stat["median_s"] else 0.0
    return f"{stat['per_s']:.3f} (±{iqr_rate:.3f})"


def render_models_table(result: dict[str, Any]) -> Any:
    """A rich table of :func:`benchmark_models`' result."""
    from rich.table import Table

    info, scan = result["model"], result["scan"]
    flops = result.get("gemm_flops", {})
    ceil = ", ".join(f"{k} {v['used']:,.0f}" for k, v in result.get("matmul_ceiling_gflops", {}).items())
    table = Table(
        title=f"{info['family']}-{info['variant']} ({info['parameters']:,} params) on {Path(scan['path']).name}: "
        f"{scan['points']:,} points, {scan['voxels']:,} voxels, {result['settings']['threads']} threads",
        caption=f"GEMM floor: {flops.get('forward_gflop', 0):,.1f} GFLOP per forward, "
        f"{flops.get('train_gflop', 0):,.1f} per train step; mm ceiling GFLOP/s (same run): {ceil}; "
        "floor frac = floor time / median time",
    )
    for col in (
        "backend",
        "precision",
        "status",
        "max abs err",
        "max rel err",
        "train it/s (IQR)",
        "infer scans/s (IQR)",
        "peak train MiB",
        "peak infer MiB",
        "native fp32 ×",
        "floor frac train / infer",
    ):
        table.add_column(col, justify="left" if col in ("backend", "precision", "status") else "right")
    for row in result["results"]:
        parity = row.get("parity") or {}
        mem = row.get("memory") or {}
        ratio = row.get("native_fp32_speedup_over_this")
        table.add_row(
            row["backend"],
            row["precision"],
            "ok" if row["available"] else f"unavailable: {row['reason']}",
            f"{parity['max_abs']:.2e}" if parity else "-",
            f"{parity['max_rel']:.2e}" if parity else "-",
            _fmt_rate(row.get("train")),
            _fmt_rate(row.get("infer")),
            f"{mem['train']['peak_mb']:.0f}" if mem.get("train", {}).get("peak_mb") else "-",
            f"{mem['infer']['peak_mb']:.0f}" if mem.get("infer", {}).get("peak_mb") else "-",
            f"{ratio['train']:.2f} / {ratio['infer']:.2f}" if ratio else "-",
            f"{row['floor']['train_fraction']:.2f} / {row['floor']['infer_fraction']:.2f}" if "floor" in row else "-",
        )
    return table


def plot_models(result: dict[str, Any], path: Path) -> Path:
    """Bar chart (PNG) of training it/s and inference scans/s per backend and precision."""
    rows = [r for r in result["results"] if "train" in r]
    labels = [f"{r['backend']}\n{r['precision']}" for r in rows]
    panels = [
        ("training iterations/s", [r["train"]["per_s"] for r in rows]),
        ("inference scans/s", [r["infer"]["per_s"] for r in rows]),
    ]
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return _plot_pil(labels, panels, path, result)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, (title, values) in zip(axes, panels, strict=True):
        ax.bar(range(len(values)), values, color="#4878a8")
        ax.set_xticks(range(len(values)), labels, fontsize=8)
        ax.set_title(title)
    fig.suptitle(f"{result['model']['family']}-{result['model']['variant']}, {result['scan']['voxels']:,} voxels")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _plot_pil(labels: list[str], panels: list[tuple[str, list[float]]], path: Path, result: dict[str, Any]) -> Path:
    from PIL import Image, ImageDraw

    width, height, margin = 1000, 420, 50
    img = Image.new("RGB", (width, height), "white")
    draw = ImageDraw.Draw(img)
    title = f"{result['model']['family']}-{result['model']['variant']}, {result['scan']['voxels']:,} voxels"
    draw.text((margin, 10), title, fill="black")
    panel_w = (width - 3 * margin) // 2
    colours = ["#4878a8", "#e49444", "#6a9f58", "#d1615d", "#85b6b2", "#a87c9f"]
    for p, (name, values) in enumerate(panels):
        x0 = margin + p * (panel_w + margin)
        top, bottom = 50, height - 70
        draw.text((x0, 30), name, fill="black")
        draw.line([(x0, bottom), (x0 + panel_w, bottom)], fill="black")
        draw.line([(x0, top), (x0, bottom)], fill="black")
        vmax = max(values) if values and max(values) > 0 else 1.0
        slot = panel_w / max(len(values), 1)
        for i, (label, value) in enumerate(zip(labels, values, strict=True)):
            h = (bottom - top) * value / vmax
            bx = x0 + i * slot + slot * 0.15
            draw.rectangle([bx, bottom - h, bx + slot * 0.7, bottom], fill=colours[i % len(colours)])
            draw.text((bx, bottom - h - 12), f"{value:.3g}", fill="black")
            draw.multiline_text((bx, bottom + 5), label, fill="black")
    img.save(path, format="PNG")
    return path
