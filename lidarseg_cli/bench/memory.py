"""Peak memory and time of training and inference on an aggregated multi-sweep scan of millions of points.

    python -m lidarseg_cli.bench.memory [--sweeps 30] [--spacing 2] [--variants 18-w16 34-w32] [--threads 1]

The scan: ``--sweeps`` real SemanticKITTI scans (tests/data/semantickitti, cycled), each turned
by a random yaw and placed ``--spacing`` m further along x (a drive of stacked sweeps that share no
voxel: the worst case for the voxel count), with the real labels. Every case runs in its own
process, so its peak RSS (``ru_maxrss``) is its own:

* ``train``: one AdamW step (forward, loss, backward) with the preset's voxel cap
  (``dataset.max_voxels = 80000``), and uncapped on 3 sweeps (per-voxel cost, extrapolated);
* ``infer``: the plain path (``forward_logits`` + argmax), the one-pass bounded path (voxel-level
  argmax, no ``[N, C]`` logits), exact tiles (``eval.max_voxels``, overlap = receptive field) and
  approximate tiles (``eval.tile_overlap`` = 2 m), with the agreement of the predictions.

A one-pass case whose extrapolated peak exceeds 70 % of the available memory is not run; its
estimate is printed instead. Not a test: a measurement for docs/benchmarks.md (random weights:
memory and time do not depend on them, the agreement of approximate tiles does).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

SEQUENCE = Path("tests/data/semantickitti/sequences/00")
"""The real scans it aggregates: run from a checkout of the repository (the samples are not in the wheel)."""
VOXEL_SIZE = 0.05  # the SemanticKITTI presets'
TRAIN_CAP = 80_000  # dataset.max_voxels of the SemanticKITTI presets
SMALL = 3  # sweeps of the runs that measure the per-voxel cost of the one-pass paths


def aggregated_scan(sweeps: int, spacing: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Points ``[N, 4]`` and train-id labels ``[N]`` of ``sweeps`` stacked real scans."""
    from lidarseg_cli.datasets.semantickitti import INFO

    bins = sorted((SEQUENCE / "velodyne").glob("*.bin"))
    if not bins:
        raise SystemExit(f"no scans under {SEQUENCE}")
    rng = np.random.default_rng(seed)
    points, labels = [], []
    for i in range(sweeps):
        path = bins[i % len(bins)]
        p = np.fromfile(path, dtype=np.float32).reshape(-1, 4).copy()
        angle = rng.uniform(-np.pi, np.pi)
        rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]], dtype=np.float32)
        p[:, :2] = p[:, :2] @ rot.T + np.array([i * spacing, 0.0], dtype=np.float32)
        points.append(p)
        raw = np.fromfile(SEQUENCE / "labels" / f"{path.stem}.label", dtype=np.uint32)
        labels.append(INFO.map_labels(raw).astype(np.int64))
    return np.concatenate(points), np.concatenate(labels)


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux


def available_mb() -> float:
    with open("/proc/meminfo") as f:
        info = dict(line.split(":", 1) for line in f)
    return int(info["MemAvailable"].split()[0]) / 1024


# --------------------------------------------------------------------------------------------------
# One case (child process)


def run_case(args: argparse.Namespace) -> dict[str, Any]:
    from lidarseg_cli.backends.native import backend
    from lidarseg_cli.config.schema import EvalConfig
    from lidarseg_cli.data.batch import PointBatch
    from lidarseg_cli.engine.chunking import TILE_CELL, halo_cells, plan_tiles
    from lidarseg_cli.engine.evaluation import forward_logits, predict
    from lidarseg_cli.models import create_model

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    points, labels = aggregated_scan(args.sweeps, args.spacing)
    cap = None if args.cap == 0 else args.cap
    model = create_model(
        "minkunet", args.variant, num_classes=19, voxel_size=VOXEL_SIZE, max_voxels=cap, backend=backend
    )
    batch = PointBatch(torch.from_numpy(points), torch.tensor([0, len(points)]), torch.from_numpy(labels))
    voxels = model.voxelize(batch)
    out: dict[str, Any] = {"points": len(points), "voxels": voxels.num_voxels}
    if args.case == "infer" and args.mode == "tiled":
        cells = torch.div(voxels.coords[:, 1:3].long(), TILE_CELL, rounding_mode="floor").numpy()
        tiles = plan_tiles(cells, args.max_voxels, halo_cells(model, args.overlap))
        out.update(tiles=len(tiles), largest=max(t.voxels for t in tiles), seen=sum(t.voxels for t in tiles))
    del voxels
    device = torch.device("cpu")
    base = rss_mb()
    started = time.perf_counter()
    if args.case == "train":
        model.train()
        from lidarseg_cli.engine.optim import adamw

        optimizer = adamw(model.parameters(), lr=1e-3)
        loss = model.training_loss(batch)
        loss.backward()
        optimizer.step()
        out["loss"] = float(loss)
    elif args.mode == "plain":
        pred = forward_logits(model, batch, device).argmax(dim=1)
    else:
        limits = EvalConfig(max_voxels=args.max_voxels if args.mode == "tiled" else None, tile_overlap=args.overlap)
        pred = predict(model, batch, device, limits=limits)
    out["seconds"] = time.perf_counter() - started
    out["base_mb"] = base
    out["peak_mb"] = peak_mb()
    if args.case == "infer" and args.save:
        np.save(args.save, pred.numpy().astype(np.int16))
    return out


# --------------------------------------------------------------------------------------------------
# The matrix (parent process)


def child(common: list[str], *extra: str) -> dict[str, Any]:
    cmd = [sys.executable, "-m", "lidarseg_cli.bench.memory", *common, *extra]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        return {"error": (proc.stderr.strip().splitlines() or [f"exit {proc.returncode}"])[-1]}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sweeps", type=int, default=30)
    parser.add_argument("--spacing", type=float, default=2.0, help="metres between consecutive sweeps")
    parser.add_argument("--variants", nargs="+", default=["18-w16", "34-w32"])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--exact-cap", type=int, default=1_600_000, help="eval.max_voxels of the exact tiles")
    parser.add_argument("--approx-cap", type=int, default=400_000, help="eval.max_voxels of the 2 m tiles")
    parser.add_argument("--json", type=Path, help="also write every measurement here")
    parser.add_argument(
        "--budget-mb", type=float, help="largest estimated peak run at full size (default 70%% available)"
    )
    parser.add_argument("--render", type=Path, help="only print the table of a --json file")
    # one case (internal)
    parser.add_argument("--case", choices=["train", "infer"])
    parser.add_argument("--variant", default="18-w16")
    parser.add_argument("--mode", choices=["plain", "onepass", "tiled"], default="onepass")
    parser.add_argument("--cap", type=int, default=TRAIN_CAP, help="training voxel cap (0 = none)")
    parser.add_argument("--max-voxels", type=int, default=0)
    parser.add_argument("--overlap", type=float, default=None)
    parser.add_argument("--save", default="")
    args = parser.parse_args()
    if args.case is not None:
        print(json.dumps(run_case(args)))
        return
    if args.render is not None:
        render(json.loads(args.render.read_text()))
        return

    rows: list[dict[str, Any]] = []
    tmp = Path(tempfile.mkdtemp(prefix="bench_memory_"))
    budget = args.budget_mb if args.budget_mb is not None else 0.7 * available_mb()

    def record(variant: str, what: str, sweeps: int, result: dict[str, Any]) -> dict[str, Any]:
        row = {"variant": variant, "case": what, "sweeps": sweeps, **result}
        rows.append(row)
        print(json.dumps(row), file=sys.stderr, flush=True)
        return row

    def base_args(sweeps: int, variant: str) -> list[str]:
        return [
            "--sweeps",
            str(sweeps),
            "--spacing",
            str(args.spacing),
            "--threads",
            str(args.threads),
            "--variant",
            variant,
        ]

    def one_pass(variant: str, what: str, extra: list[str], save: Path | None = None) -> bool:
        """Measure on SMALL sweeps, extrapolate per voxel; run at full size (saving) only if that fits."""
        small = record(variant, what, SMALL, child([*base_args(SMALL, variant), *extra]))
        if "error" in small:
            return False
        per_voxel = (small["peak_mb"] - small["base_mb"]) / small["voxels"]
        estimate = full["base_mb"] + per_voxel * full["voxels"]
        if estimate > budget:
            record(variant, what, args.sweeps, {"skipped": True, "estimate_mb": estimate, "voxels": full["voxels"]})
            return False
        saving = ["--save", str(save)] if save is not None else []
        result = record(
            variant,
            what,
            args.sweeps,
            {**child([*base_args(args.sweeps, variant), *extra, *saving]), "estimate_mb": estimate},
        )
        return "error" not in result

    full: dict[str, Any] = {}
    for variant in args.variants:
        train = child([*base_args(args.sweeps, variant), "--case", "train"])
        r = record(variant, f"train, cap {TRAIN_CAP}", args.sweeps, train)
        full = {"voxels": r.get("voxels", 0), "base_mb": r.get("base_mb", 0.0)}
        one_pass(variant, "train, no cap", ["--case", "train", "--cap", "0"])
        preds: dict[str, Path] = {}
        for mode, what in (("plain", "infer, plain (point logits)"), ("onepass", "infer, one pass (voxel argmax)")):
            save = tmp / f"{variant}-{mode}.npy"
            if one_pass(variant, what, ["--case", "infer", "--mode", mode], save):
                preds[mode] = save
        for name, cap, overlap in (("exact", args.exact_cap, None), ("2 m", args.approx_cap, 2.0)):
            if name == "exact" and variant != "18-w16":
                continue  # a 23.5 m receptive field: exact tiles save little on a scan this compact
            save = tmp / f"{variant}-{name}.npy"
            extra = ["--case", "infer", "--mode", "tiled", "--max-voxels", str(cap), "--save", str(save)]
            extra += ["--overlap", str(overlap)] if overlap is not None else []
            result = child([*base_args(args.sweeps, variant), *extra])
            if "error" not in record(variant, f"infer, tiles {name} (max_voxels {cap})", args.sweeps, result):
                preds[name] = save
        reference = "onepass" if "onepass" in preds else "exact" if "exact" in preds else None
        if reference is not None:
            ref = np.load(preds[reference])
            for name, path in preds.items():
                if name != reference:
                    same = float((np.load(path) == ref).mean())
                    rows.append({"variant": variant, "agreement": name, "with": reference, "same": same})
                    print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    print(f"\n{args.sweeps} sweeps, {args.spacing} m apart, voxel {VOXEL_SIZE} m, {args.threads} thread(s)\n")
    render(rows)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")


def render(rows: list[dict[str, Any]]) -> None:
    """The measurements as a Markdown table, then the agreement of the predictions."""
    print(
        "| model | case | sweeps | points | voxels | tiles (largest window, seen/V) | time s | peak RSS MB | base MB |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        if "agreement" in r:
            continue
        head = f"| {r['variant']} | {r['case']} | {r['sweeps']} |"
        if r.get("skipped"):
            print(f"{head} | {r['voxels']} | | not run | est. {r['estimate_mb']:.0f} | |")
        elif "error" in r:
            print(f"{head} | | | | error: {r['error']} | | |")
        else:
            tiles = f"{r['tiles']} ({r['largest']}, {r['seen'] / r['voxels']:.2f})" if "tiles" in r else ""
            print(
                f"{head} {r['points']} | {r['voxels']} | {tiles} | {r['seconds']:.1f} | {r['peak_mb']:.0f} | "
                f"{r['base_mb']:.0f} |"
            )
    for r in rows:
        if "agreement" in r:
            print(
                f"{r['variant']}: '{r['agreement']}' predicts like '{r['with']}' on {r['same'] * 100:.3f} % of points"
            )


if __name__ == "__main__":
    main()
