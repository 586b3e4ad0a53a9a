"""``lidarseg prepare``: read a data set once and cache it in HDF5 (or generate the synthetic one).

Heavy modules (numpy, h5py, the dataset plugins) are imported inside the commands so that
``lidarseg --help`` stays fast; torch is never imported here.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from types import TracebackType
from typing import Annotated, Any

import typer

from lidarseg_cli.cli.options import JsonOption
from lidarseg_cli.cli.output import emit_json, stderr
from lidarseg_cli.errors import UsageError

app = typer.Typer(
    help="Prepare a data set: generate (synthetic) or read and cache it in HDF5 for fast training.",
    no_args_is_help=True,
)

CacheDirOption = Annotated[
    Path | None,
    typer.Option(
        "--cache-dir",
        help="Where cache files go (default: $LIDARSEG_CACHE_DIR, else the user cache dir, e.g. ~/.cache/lidarseg).",
    ),
]
WorkersOption = Annotated[
    int, typer.Option("--workers", "-j", min=0, help="Parallel reader processes (0 = one per CPU core).")
]
RebuildOption = Annotated[
    bool, typer.Option("--rebuild", help="Rebuild caches even if current; also replaces a corrupt or foreign file.")
]
VerifyOption = Annotated[
    bool,
    typer.Option(
        "--verify",
        help="Read each cache whole and check every scan's checksum; damage is exit 4 naming the scans "
        "(with --rebuild: reported, then rebuilt).",
    ),
]
CompressionOption = Annotated[
    str,
    typer.Option(
        "--compression", help="HDF5 filter of the cache datasets: none (fastest reads, default), lzf or gzip1..gzip9."
    ),
]


class _Bars:
    """Rich progress on stderr (scans done / total, scans per second, ETA); a factory per split."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled
        self.progress: Any = None

    def __enter__(self) -> _Bars:
        if self.enabled:
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TaskProgressColumn,
                TextColumn,
                TimeRemainingColumn,
            )

            self.progress = Progress(
                TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("scans"),
                TaskProgressColumn(), TextColumn("{task.fields[rate]}"), TimeRemainingColumn(),
                console=stderr(), transient=False,
            )  # fmt: skip
            self.progress.start()
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None) -> None:
        if self.progress is not None:
            self.progress.stop()

    def __call__(self, description: str, total: int) -> _Bar | None:
        if self.progress is None:
            return None
        return _Bar(self.progress, self.progress.add_task(description, total=total, rate=""))


class _Bar:
    def __init__(self, progress: Any, task: Any) -> None:
        self.progress, self.task, self.t0, self.n = progress, task, time.perf_counter(), 0

    def advance(self, n: int) -> None:
        self.n += n
        rate = self.n / max(time.perf_counter() - self.t0, 1e-9)
        self.progress.update(self.task, advance=n, rate=f"{rate:.1f} scans/s")

    def close(self) -> None:
        self.progress.refresh()


def _workers(n: int) -> int:
    return n if n > 0 else max(1, os.cpu_count() or 1)


def _report(dataset: str, root: str, results: list[dict[str, Any]], as_json: bool, extra: dict[str, Any]) -> None:
    if as_json:
        emit_json("lidarseg.prepare/1", {"dataset": dataset, "root": root, **extra, "splits": results})
        return
    for r in results:
        rate = r["scans"] / r["seconds"] if r["seconds"] > 0 else 0.0
        what = (
            f"{r['status']:<7} {r['split']:<6} {r['scans']:>6} scans {r.get('points', 0):>12,} points "
            f"{r['bytes'] / 1e6:>9.1f} MB"
        )
        if r["status"] != "reused":
            what += f"  {r['seconds']:.1f} s ({rate:.1f} scans/s"
            what += f", {r['resumed_scans']} resumed)" if r.get("resumed_scans") else ")"
        typer.echo(f"{what}  {r['path']}")
        stats = r.get("label_stats")
        if stats and stats.get("labelled"):
            typer.echo(
                f"        {r['split']:<6} {stats['kind']}: {stats['scribbled_fraction']:.2%} of points labelled "
                f"({stats['scribbled_points']:,}), {stats['trainable_fraction']:.2%} in evaluated classes "
                f"({stats['trainable_points']:,}); the rest is ignored (255)"
            )


def _run(
    dataset: str,
    cfg: Any,
    splits: list[str] | None,
    workers: int,
    rebuild: bool,
    compression: str,
    as_json: bool,
    extra: dict[str, Any] | None = None,
    verify: bool = False,
) -> None:
    from lidarseg_cli.datasets.cache import DEFAULT_COMPRESSION, check_compression
    from lidarseg_cli.plugins import PluginRegistry

    try:
        check_compression(compression or DEFAULT_COMPRESSION)
    except ValueError as exc:
        raise UsageError(str(exc), hint="--compression none|lzf|gzip1..gzip9") from None
    spec = PluginRegistry().load("datasets", dataset)
    err = stderr()

    def log(msg: str) -> None:
        err.print(msg, highlight=False, markup=False)

    with _Bars(enabled=True) as bars:
        results = spec.prepare(
            cfg,
            splits=splits,
            workers=_workers(workers),
            rebuild=rebuild,
            verify=verify,
            progress=bars,
            log=log,
            compression=compression,
        )
    root = str(spec.resolve_root(cfg))
    _report(dataset, root, results, as_json, extra or {})


@app.command("semantickitti")
def semantickitti(
    root: Annotated[
        Path | None,
        typer.Option(
            "--root",
            "-r",
            help="SemanticKITTI root: the folder that contains sequences/SS/velodyne (default: "
            "$LIDARSEG_DATA/semantickitti, else ./data/semantickitti).",
        ),
    ] = None,
    split: Annotated[
        list[str] | None,
        typer.Option(
            "--split",
            "-s",
            help="Split to cache (repeatable; default: train, val and test of the official splits, or of --sequences).",
        ),
    ] = None,
    sequences: Annotated[
        list[str] | None,
        typer.Option(
            "--sequences",
            help="Comma-separated sequences of the --split at the same position, e.g. "
            "--split train --sequences 00,01 (default: the official sequences).",
        ),
    ] = None,
    labels: Annotated[
        str, typer.Option("--labels", help="Label folder: labels (full annotations) or scribbles (ScribbleKITTI).")
    ] = "labels",
    cache_dir: CacheDirOption = None,
    workers: WorkersOption = 0,
    rebuild: RebuildOption = False,
    verify: VerifyOption = False,
    compression: CompressionOption = "none",
    as_json: JsonOption = False,
) -> None:
    """Read every scan of the chosen SemanticKITTI splits once and write one HDF5 cache file per split.

    Resumable: an interrupted run keeps its finished scans and a rerun continues; a cache whose
    sources are unchanged is reused, a changed one rebuilt (the old file stays until the new one is
    complete).
    """
    from lidarseg_cli.config.schema import DatasetConfig

    splits = list(split or [])
    custom = _split_scopes(splits, list(sequences or []), "sequences")
    if labels not in ("labels", "scribbles"):
        raise UsageError(f"--labels must be labels or scribbles, not {labels!r}")
    cfg = DatasetConfig(
        name="semantickitti",
        root=str(root) if root else None,
        splits=custom,
        labels=labels,  # type: ignore[arg-type]
        cache_dir=str(cache_dir) if cache_dir else None,
    )
    _run("semantickitti", cfg, splits or None, workers, rebuild, compression, as_json, verify=verify)


@app.command("synthetic")
def synthetic(
    scans: Annotated[int, typer.Option("--scans", min=1, help="Training scans to generate (sequence 00).")] = 48,
    val_scans: Annotated[int, typer.Option("--val-scans", min=1, help="Validation scans (sequence 01).")] = 8,
    test_scans: Annotated[int, typer.Option("--test-scans", min=0, help="Test scans (sequence 02).")] = 4,
    seed: Annotated[int, typer.Option("--seed", min=0, help="Seed of the scenes; val and test derive their own.")] = 0,
    root: Annotated[
        Path | None,
        typer.Option(
            "--root",
            "-r",
            help="Where the scans are written (default: the user data dir, e.g. ~/.local/share/lidarseg/synthetic).",
        ),
    ] = None,
    cache_dir: CacheDirOption = None,
    workers: WorkersOption = 0,
    rebuild: RebuildOption = False,
    verify: VerifyOption = False,
    compression: CompressionOption = "none",
    as_json: JsonOption = False,
) -> None:
    """Generate the synthetic street-scene data set (SemanticKITTI layout and labels) and cache it.

    Deterministic for a seed; an existing data set with the same settings is reused, so this is
    cheap to rerun. Training presets on `synthetic` do this step automatically.
    """
    from lidarseg_cli.config.schema import DatasetConfig, SyntheticConfig

    cfg = DatasetConfig(
        name="synthetic", root=str(root) if root else None, cache_dir=str(cache_dir) if cache_dir else None,
        synthetic=SyntheticConfig(train_scans=scans, val_scans=val_scans, test_scans=test_scans, seed=seed),
    )  # fmt: skip
    extra = {"synthetic": {"train_scans": scans, "val_scans": val_scans, "test_scans": test_scans, "seed": seed}}
    _run("synthetic", cfg, None, workers, rebuild, compression, as_json, extra, verify=verify)


def _split_scopes(splits: list[str], scopes: list[str], what: str) -> dict[str, list[str]]:
    """``--split S --<what> a,b`` pairs -> {split: [a, b]}; UsageError when the counts differ.

    ``--split`` without any ``--<what>`` keeps each split's official sequences or scenes (empty result).
    """
    if not scopes:
        return {}
    if len(scopes) != len(splits):
        raise UsageError(
            f"{len(scopes)} --{what} for {len(splits)} --split",
            hint=f"give one --{what} per --split, e.g. --split train --{what} A,B --split val --{what} C",
        )
    return {s: [q.strip() for q in v.split(",") if q.strip()] for s, v in zip(splits, scopes, strict=True)}


@app.command("nuscenes")
def nuscenes(
    root: Annotated[
        Path | None,
        typer.Option(
            "--root",
            "-r",
            help="nuScenes dataroot: the folder with samples/, lidarseg/ and v1.0-*/ (default: "
            "$LIDARSEG_DATA/nuscenes, else ./data/nuscenes).",
        ),
    ] = None,
    version: Annotated[
        str, typer.Option("--version", help="Release folder: v1.0-trainval, v1.0-test or v1.0-mini.")
    ] = "v1.0-trainval",
    split: Annotated[
        list[str] | None,
        typer.Option(
            "--split",
            "-s",
            help="Split to cache (repeatable; default: the release's official splits — train/val, test, or "
            "mini_train/mini_val).",
        ),
    ] = None,
    scenes: Annotated[
        list[str] | None,
        typer.Option(
            "--scenes",
            help="Comma-separated scene names of the --split at the same position, e.g. --split tiny "
            "--scenes scene-0061,scene-0103 (default: the official scenes).",
        ),
    ] = None,
    cache_dir: CacheDirOption = None,
    workers: WorkersOption = 0,
    rebuild: RebuildOption = False,
    verify: VerifyOption = False,
    compression: CompressionOption = "none",
    as_json: JsonOption = False,
) -> None:
    """Read the key-frame LIDAR_TOP scans of nuScenes-lidarseg splits once and cache them in HDF5.

    Reads the official JSON tables directly (no devkit needed); each cached scan keeps its
    sample_data token (scan id ``scene-NNNN/<token>``), which submissions are keyed by.
    """
    from lidarseg_cli.config.schema import DatasetConfig

    splits = list(split or [])
    custom = _split_scopes(splits, list(scenes or []), "scenes")
    cfg = DatasetConfig(
        name="nuscenes", root=str(root) if root else None, version=version, splits=custom,
        cache_dir=str(cache_dir) if cache_dir else None,
    )  # fmt: skip
    _run("nuscenes", cfg, splits or None, workers, rebuild, compression, as_json, {"version": version}, verify=verify)


@app.command("scribblekitti")
def scribblekitti(
    root: Annotated[
        Path | None,
        typer.Option(
            "--root",
            "-r",
            help="SemanticKITTI root whose training sequences also have scribbles/ (ScribbleKITTI; default: "
            "$LIDARSEG_DATA/scribblekitti, else ./data/scribblekitti).",
        ),
    ] = None,
    split: Annotated[
        list[str] | None,
        typer.Option("--split", "-s", help="Split to cache (repeatable; default: train, val and test)."),
    ] = None,
    sequences: Annotated[
        list[str] | None,
        typer.Option("--sequences", help="Comma-separated sequences of the --split at the same position."),
    ] = None,
    cache_dir: CacheDirOption = None,
    workers: WorkersOption = 0,
    rebuild: RebuildOption = False,
    verify: VerifyOption = False,
    compression: CompressionOption = "none",
    as_json: JsonOption = False,
) -> None:
    """Cache ScribbleKITTI: training splits read scribbles/, the others the full labels/ (val = 08).

    Prints (and puts in --json, as ``label_stats``) each split's labelled fraction: scribbled points
    and points in evaluated classes; unscribbled points are ignore (255) and give no loss.
    """
    from lidarseg_cli.config.schema import DatasetConfig

    splits = list(split or [])
    custom = _split_scopes(splits, list(sequences or []), "sequences")
    cfg = DatasetConfig(
        name="scribblekitti",
        root=str(root) if root else None,
        splits=custom,
        cache_dir=str(cache_dir) if cache_dir else None,
    )
    _run("scribblekitti", cfg, splits or None, workers, rebuild, compression, as_json, verify=verify)
