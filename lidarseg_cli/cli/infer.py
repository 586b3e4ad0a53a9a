"""``lidarseg infer``: predict labels for scans and write them in the official formats."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated, Any

import typer

from lidarseg_cli.cli.options import BackendOption, CheckpointOption, DeviceOption, JsonOption, SetOption
from lidarseg_cli.cli.output import emit_json, stderr
from lidarseg_cli.errors import UsageError

SCHEMA = "lidarseg.infer/1"
FORMATS = ("label", "npy")


def infer(
    checkpoint: CheckpointOption,
    inputs: Annotated[list[Path], typer.Argument(help="Scan files (.bin) or SemanticKITTI sequence folders.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Output folder for the predictions.")] = Path("predictions"),
    fmt: Annotated[str, typer.Option("--format", help="label (official uint32 raw ids) or npy (train ids).")] = "label",
    submission: Annotated[
        str | None, typer.Option("--submission", help="zip: also pack an official submission.")
    ] = None,
    render: Annotated[Path | None, typer.Option("--render", help="Write a bird's-eye-view PNG per scan here.")] = None,
    tta: Annotated[bool, typer.Option("--tta", help="Test-time augmentation as configured in the preset.")] = False,
    overrides: SetOption = None,
    amp: Annotated[bool, typer.Option("--amp/--no-amp", help="Run inference under autocast.")] = False,
    backend: BackendOption = None,
    device: DeviceOption = "auto",
    as_json: JsonOption = False,
) -> None:
    """Run a trained model on new scans; every input point gets a label.

    Scans of …/sequences/SS go to OUT/sequences/SS/predictions/NNNNNN.label (uint32 raw ids, the official format).

    Other .bin files go to OUT/<stem>.label; --format npy writes uint8 train ids; --submission zip packs a zip.
    """
    if fmt not in FORMATS:
        raise UsageError(f"--format {fmt!r} is not supported", hint=f"use one of: {', '.join(FORMATS)}")
    if submission is not None and submission != "zip":
        raise UsageError(f"--submission {submission!r} is not supported", hint="use --submission zip")
    if submission is not None and fmt != "label":
        raise UsageError("a submission needs raw-id .label files", hint="drop --format npy")

    import numpy as np

    from lidarseg_cli.data.batch import collate
    from lidarseg_cli.datasets.base import ScanRef, read_kitti_scan
    from lidarseg_cli.engine.evaluation import predict
    from lidarseg_cli.engine.predictions import (
        expand_inputs,
        prediction_path,
        refuse_inside,
        render_bev,
        to_raw_labels,
        write_atomic,
        write_submission,
    )
    from lidarseg_cli.engine.restore import restore

    scans = expand_inputs(list(inputs))
    roots = sorted({s.dataset_root for s in scans})
    refuse_inside(out, roots)
    if render is not None:
        refuse_inside(render, roots)
    restored = restore(checkpoint, overrides=list(overrides or []), backend=backend, device=device, amp=amp)
    if restored.config.dataset.root:
        refuse_inside(out, [Path(restored.config.dataset.root)])
    labels = restored.labels
    if fmt == "label" and labels.train_to_raw is None:
        raise UsageError(f"data set {labels.name!r} has no raw-id inverse map", hint="use --format npy")
    if render is not None and labels.palette is None:
        raise UsageError(f"data set {labels.name!r} has no colour palette to render with")
    if submission is not None and not any(s.sequence is not None for s in scans):
        raise UsageError("a submission needs sequence inputs (…/sequences/SS)", hint="pass sequence folders")

    tta_cfg = restored.config.eval if tta else None
    tta_stats: dict[str, Any] = {}
    log = stderr()
    outputs: list[dict[str, Any]] = []
    label_files: list[tuple[str, str, Path]] = []
    total_points = 0
    started = time.perf_counter()
    for i, scan in enumerate(scans, 1):
        item = read_kitti_scan(ScanRef(scan.scan_id, scan.path, None))
        batch = collate([{"points": item.points, "labels": None, "scan_id": scan.scan_id, "path": str(scan.path)}])
        pred = predict(restored.model, batch, restored.device, amp, tta_cfg, tta_stats).numpy()
        target = prediction_path(out, scan, fmt)
        if fmt == "label":
            write_atomic(target, to_raw_labels(pred, labels.train_to_raw or ()).tobytes())
            if scan.sequence is not None:
                label_files.append((scan.sequence, scan.frame, target))
        else:
            ids = np.where((pred >= 0) & (pred < labels.num_classes), pred, labels.ignore_index).astype(np.uint8)
            target.parent.mkdir(parents=True, exist_ok=True)
            np.save(target, ids)
        if render is not None:
            name = f"{scan.sequence}_{scan.frame}.png" if scan.sequence is not None else f"{scan.frame}.png"
            render_bev(item.points, pred, labels.palette or (), render / name)
        total_points += int(pred.shape[0])
        outputs.append(
            {"scan": scan.scan_id, "input": str(scan.path), "output": str(target), "points": int(pred.shape[0])}
        )
        elapsed = time.perf_counter() - started
        if not as_json or i == len(scans):
            log.print(
                f"[{i}/{len(scans)}] {scan.scan_id}: {pred.shape[0]} points ({i / elapsed:.2f} scans/s)",
                highlight=False,
            )
    seconds = time.perf_counter() - started
    zip_path = write_submission(out, label_files) if submission is not None else None
    if submission is not None:
        skipped = sum(1 for s in scans if s.sequence is None)
        if skipped:
            log.print(f"warning: {skipped} loose .bin scan(s) are not part of the submission", highlight=False)
    rate = len(scans) / seconds if seconds > 0 else float("inf")
    log.print(f"{len(scans)} scans in {seconds:.2f}s ({rate:.2f} scans/s) → {out}", highlight=False)
    if as_json:
        emit_json(
            SCHEMA,
            {
                "checkpoint": str(restored.path),
                "checkpoint_sha256": restored.sha256,
                "out": str(out),
                "format": fmt,
                "scans": len(scans),
                "points": total_points,
                "seconds": seconds,
                "scans_per_second": rate,
                "submission": None if zip_path is None else str(zip_path),
                "render": None if render is None else str(render),
                "backend": restored.backend_name,
                "device": str(restored.device),
                "outputs": outputs,
            },
        )
