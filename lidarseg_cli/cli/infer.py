"""``lidarseg infer``: predict labels for scans and point clouds and write them in the official formats."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from lidarseg_cli.cli.options import BackendOption, CheckpointOption, DeviceOption, JsonOption, SetOption
from lidarseg_cli.cli.output import emit_json, stderr
from lidarseg_cli.errors import DataError, UsageError

if TYPE_CHECKING:
    import numpy as np
    from rich.console import Console

    from lidarseg_cli.engine.predictions import ScanInput
    from lidarseg_cli.engine.restore import Restored
    from lidarseg_cli.io.pointclouds import PointCloud
    from lidarseg_cli.io.sensors import SensorSpec

SCHEMA = "lidarseg.infer/1"
FORMATS = ("label", "npy")
SUBMISSIONS = ("zip", "nuscenes")
KEEP_POINTS = 20_000_000
"""Custom point clouds decoded by the up-front check are kept for prediction up to this many points in all."""


def infer(
    checkpoint: CheckpointOption,
    inputs: Annotated[
        list[Path] | None,
        typer.Argument(
            help="Scans: SemanticKITTI .bin files or sequence folders, or point clouds (.pcd, .ply, .npy, .npz, "
            ".las, .laz, nuScenes .pcd.bin); none with --submission nuscenes.",
            show_default=False,
        ),
    ] = None,
    out: Annotated[
        Path | None,
        typer.Option(
            "--out",
            "-o",
            help="Output folder (default: ./predictions; point clouds: next to each input).",
            show_default=False,
        ),
    ] = None,
    fmt: Annotated[
        str, typer.Option("--format", help="label (uint32 raw ids, the official format) or npy (uint8 train ids).")
    ] = "label",
    submission: Annotated[
        str | None,
        typer.Option(
            "--submission",
            help="zip: also pack a SemanticKITTI submission zip; nuscenes: predict a whole nuScenes eval set "
            "into the nuScenes-lidarseg submission layout.",
        ),
    ] = None,
    eval_set: Annotated[
        str | None,
        typer.Option(
            "--eval-set", help="nuScenes eval set of the submission: train, val, test, mini_train or mini_val."
        ),
    ] = None,
    root: Annotated[
        Path | None,
        typer.Option("--root", help="nuScenes dataroot of the submission (default: the checkpoint's dataset.root)."),
    ] = None,
    version: Annotated[
        str | None,
        typer.Option(
            "--version", help="nuScenes release: v1.0-trainval, v1.0-test or v1.0-mini (default: the checkpoint's)."
        ),
    ] = None,
    use_external: Annotated[
        bool,
        typer.Option(
            "--use-external", help="Declare external data or pre-training in the nuScenes submission.json meta."
        ),
    ] = False,
    sensor: Annotated[
        str | None,
        typer.Option(
            "--sensor",
            help="Sensor of the input scans for range-view models (cenet, frnet): hdl64, hdl32, vlp16, os1-64, "
            "or beams=N,fov_up=DEG,fov_down=DEG (keys left out keep the model's). Ignored by other models.",
        ),
    ] = None,
    render: Annotated[Path | None, typer.Option("--render", help="Write a bird's-eye-view PNG per scan here.")] = None,
    tta: Annotated[bool, typer.Option("--tta", help="Test-time augmentation as configured in the preset.")] = False,
    strict: Annotated[
        bool,
        typer.Option(
            "--strict",
            help="Refuse a scan with NaN or infinite coordinates (exit 4) instead of labelling those points 0 "
            "(unlabelled; 255 with --format npy), as organised driver clouds with missing returns need.",
        ),
    ] = False,
    overrides: SetOption = None,
    amp: Annotated[bool, typer.Option("--amp/--no-amp", help="Run inference under autocast.")] = False,
    backend: BackendOption = None,
    device: DeviceOption = "auto",
    as_json: JsonOption = False,
) -> None:
    """Run a trained model on new scans or point clouds; every input point gets a label.

    Scans of …/sequences/SS go to OUT/sequences/SS/predictions/NNNNNN.label (uint32 raw ids, the official
    format); other .bin files to OUT/<stem>.label. --format npy writes uint8 train ids (255 = ignore)
    instead; --submission zip also packs OUT/submission.zip.

    Point clouds (.pcd ascii/binary/binary_compressed, .ply, .npy, .npz, .las/.laz, nuScenes .pcd.bin)
    get <stem>.label (or <stem>.labels.npy) next to them, or in --out. Fields x, y, z are required
    (case-insensitive); intensity is the first of intensity, reflectance, remission, reflectivity,
    intensities, i (else 0), scaled to the models' [0, 1]: kept if within [0, 1], else ÷255 (max ≤ 255)
    or ÷65535. All inputs are checked before anything is written; a malformed file stops the run.

    --sensor sets the beam count and vertical field of view of range-view models for scans of another
    LiDAR than the training one.

    nuScenes: --submission nuscenes --eval-set val [--root DIR] [--version v1.0-trainval] predicts every
    key-frame LIDAR_TOP scan of the eval set and writes OUT/lidarseg/<eval set>/<token>_lidarseg.bin and
    OUT/<eval set>/submission.json, ready for the devkit's validate_submission.

    Points with NaN or infinite coordinates (missing returns) get label 0, unlabelled (255 in npy),
    with a count on stderr; --strict refuses such scans instead.

    Never replaces an input, nor an existing file that is not an earlier prediction of lidarseg (the
    files each run writes are listed in the folder's .lidarseg-predictions.json).
    """
    if fmt not in FORMATS:
        raise UsageError(f"--format {fmt!r} is not supported", hint=f"use one of: {', '.join(FORMATS)}")
    if submission is not None and submission not in SUBMISSIONS:
        raise UsageError(f"--submission {submission!r} is not supported", hint="use --submission zip or nuscenes")
    if submission is not None and fmt != "label":
        raise UsageError("a submission needs the official label files", hint="drop --format npy")
    nusc_only = {"--eval-set": eval_set is not None, "--root": root is not None, "--version": version is not None,
                 "--use-external": use_external}  # fmt: skip
    given = [name for name, value in nusc_only.items() if value]
    if submission != "nuscenes" and given:
        raise UsageError(f"{', '.join(given)} only apply to --submission nuscenes", hint="add --submission nuscenes")

    from lidarseg_cli.io.sensors import parse_sensor

    spec = parse_sensor(sensor) if sensor is not None else None
    from lidarseg_cli.engine.predictions import check_output_folder

    check_output_folder(out)
    check_output_folder(render, "--render")
    run = _Run(checkpoint, list(overrides or []), backend, device, amp, tta, strict)
    if submission == "nuscenes":
        from lidarseg_cli.datasets.submissions import EVAL_SETS

        if inputs:
            raise UsageError(
                "--submission nuscenes predicts the eval set's scans from the dataroot; it takes no input paths",
                hint="drop the inputs (choose the data with --eval-set, --root and --version)",
            )
        if eval_set is None:
            raise UsageError("--submission nuscenes needs --eval-set", hint=f"one of: {', '.join(EVAL_SETS)}")
        if eval_set not in EVAL_SETS:
            raise UsageError(f"unknown nuScenes eval set {eval_set!r}", hint=f"use one of: {', '.join(EVAL_SETS)}")
        _nuscenes_submission(
            run, out or Path("predictions"), eval_set, root, version, use_external, spec, render, as_json
        )
        return
    if not inputs:
        raise UsageError("no scans to predict", hint="pass scan or point-cloud files, or sequence folders")
    _predict_files(run, list(inputs), out, fmt, submission, spec, render, as_json)


@dataclasses.dataclass(frozen=True)
class _Run:
    """The options every way of predicting shares: which checkpoint, and how to run it."""

    checkpoint: Path
    overrides: list[str]
    backend: str | None
    device: str
    amp: bool
    tta: bool
    strict: bool = False

    def restore(self) -> Restored:
        from lidarseg_cli.engine.restore import restore

        return restore(
            self.checkpoint, overrides=self.overrides, backend=self.backend, device=self.device, amp=self.amp
        )


# --------------------------------------------------------------------------------------------------
# files and sequences


def _predict_files(
    run: _Run,
    inputs: list[Path],
    out: Path | None,
    fmt: str,
    submission: str | None,
    spec: SensorSpec | None,
    render: Path | None,
    as_json: bool,
) -> None:
    from lidarseg_cli.datasets.base import ScanRef, read_kitti_scan
    from lidarseg_cli.engine.predictions import (
        check_targets,
        encode_labels,
        expand_inputs,
        prediction_path,
        record_outputs,
        refuse_overwrites,
        render_bev,
        write_atomic,
        write_submission,
    )

    scans = expand_inputs(inputs)
    targets = [prediction_path(out, s, fmt) for s in scans]
    check_targets(scans, targets)
    renders = [] if render is None else [render / _render_name(s) for s in scans]
    zip_target = [] if submission is None else [(out or Path("predictions")) / "submission.zip"]
    refuse_overwrites([*targets, *renders, *zip_target])
    if submission is not None and not any(s.sequence is not None for s in scans):
        raise UsageError("a submission needs sequence inputs (…/sequences/SS)", hint="pass sequence folders")
    clouds = _check_clouds(scans, run.strict)

    log = stderr()
    restored = run.restore()
    labels = restored.labels
    if fmt == "label" and labels.train_to_raw is None:
        raise UsageError(f"data set {labels.name!r} has no raw-id inverse map", hint="use --format npy")
    if render is not None and labels.palette is None:
        raise UsageError(f"data set {labels.name!r} has no colour palette to render with")
    restored, sensor_info = _apply_sensor(restored, spec, log)

    tta_cfg = restored.config.eval if run.tta else None
    tta_stats: dict[str, Any] = {}
    outputs: list[dict[str, Any]] = []
    label_files: list[tuple[str, str, Path]] = []
    total_points = nonfinite_points = nonfinite_scans = 0
    record_outputs([*targets, *renders, *zip_target])
    started = time.perf_counter()
    for i, (scan, target) in enumerate(zip(scans, targets, strict=True)):
        entry: dict[str, Any] = {"scan": scan.scan_id, "input": str(scan.path), "format": scan.format}
        if scan.custom:
            cloud = clouds.pop(i) if i in clouds else _read_cloud(scan, run.strict)
            points = cloud.points
            entry.update(intensity_field=cloud.intensity_field, intensity_scale=cloud.intensity_scale)
        else:
            points = read_kitti_scan(ScanRef(scan.scan_id, scan.path, None), allow_nonfinite=not run.strict).points
        pred, skipped = _predict(restored, points, scan.scan_id, str(scan.path), run.amp, tta_cfg, tta_stats)
        if skipped:
            entry["nonfinite_points"] = skipped
            nonfinite_points += skipped
            nonfinite_scans += 1
        data = encode_labels(pred, fmt, labels.train_to_raw or (), labels.num_classes, labels.ignore_index)
        write_atomic(target, data)
        if fmt == "label" and scan.sequence is not None:
            label_files.append((scan.sequence, scan.frame, target))
        if render is not None:
            keep = pred >= 0
            render_bev(points[keep], pred[keep], labels.palette or (), renders[i])
        total_points += int(pred.shape[0])
        outputs.append({**entry, "output": str(target), "points": int(pred.shape[0])})
        _progress(log, as_json, i + 1, len(scans), scan.scan_id, int(pred.shape[0]), started)
    seconds = time.perf_counter() - started
    zip_path = None
    if submission is not None:
        zip_path = write_submission(out or Path("predictions"), label_files)
        skipped = sum(1 for s in scans if s.sequence is None)
        if skipped:
            log.print(f"warning: {skipped} loose scan(s) are not part of the submission", highlight=False)
    if nonfinite_points:
        log.print(
            f"{nonfinite_points} point(s) with NaN or infinite coordinates in {nonfinite_scans} of {len(scans)} "
            "scan(s) got label 0 (unlabelled); --strict refuses such scans",
            highlight=False,
            soft_wrap=True,
        )
    rate = len(scans) / seconds if seconds > 0 else float("inf")
    shown = out if out is not None else ("next to the inputs" if all(s.custom for s in scans) else Path("predictions"))
    log.print(f"{len(scans)} scans in {seconds:.2f}s ({rate:.2f} scans/s) → {shown}", highlight=False)
    if as_json:
        emit_json(
            SCHEMA,
            {
                **_summary(restored, len(scans), total_points, seconds, render, sensor_info),
                "out": None if out is None and all(s.custom for s in scans) else str(out or Path("predictions")),
                "format": fmt,
                "submission": None if zip_path is None else str(zip_path),
                "outputs": outputs,
            },
        )


def _render_name(scan: ScanInput) -> str:
    """File name of a scan's BEV render."""
    return f"{scan.sequence}_{scan.frame}.png" if scan.sequence is not None else f"{scan.frame}.png"


def _read_cloud(scan: ScanInput, strict: bool) -> PointCloud:
    from lidarseg_cli.io.pointclouds import read_pointcloud

    cloud = read_pointcloud(scan.path, allow_nonfinite=not strict)
    if len(cloud) == 0:
        raise DataError(f"point cloud {scan.path} has no points", hint="remove it from the inputs")
    return cloud


def _check_clouds(scans: list[ScanInput], strict: bool) -> dict[int, PointCloud]:
    """Decode every custom point cloud before anything is written (one-line DataError, exit 4).

    Returns the decoded clouds by input position, as many as fit in :data:`KEEP_POINTS` (the rest are
    read again when predicted).
    """
    kept: dict[int, PointCloud] = {}
    budget = KEEP_POINTS
    for i, scan in enumerate(scans):
        if scan.custom:
            cloud = _read_cloud(scan, strict)
            if len(cloud) <= budget:
                kept[i] = cloud
                budget -= len(cloud)
    return kept


# --------------------------------------------------------------------------------------------------
# nuScenes submissions


def _nuscenes_submission(
    run: _Run,
    out: Path,
    eval_set: str,
    root: Path | None,
    version: str | None,
    use_external: bool,
    spec: SensorSpec | None,
    render: Path | None,
    as_json: bool,
) -> None:
    from lidarseg_cli.config.schema import DatasetConfig
    from lidarseg_cli.datasets import nuscenes
    from lidarseg_cli.datasets.base import ScanRef
    from lidarseg_cli.datasets.submissions import NuScenesSubmissionWriter, SubmissionMeta
    from lidarseg_cli.engine.predictions import refuse_inside, render_bev

    if root is not None:  # refuse before loading anything
        refuse_inside(out, [root])
        if render is not None:
            refuse_inside(render, [root], what="--render")
    log = stderr()
    restored = run.restore()
    labels = restored.labels
    if labels.name != nuscenes.INFO.name or labels.num_classes != len(nuscenes.CLASS_NAMES):
        raise UsageError(
            f"a nuScenes submission needs a checkpoint trained on nuscenes (16 classes); this one was trained on "
            f"{labels.name!r} ({labels.num_classes} classes)",
            hint="pass a checkpoint of a nuScenes preset",
        )
    config = restored.config
    cfg = DatasetConfig(
        name="nuscenes",
        root=str(root) if root is not None else config.dataset.root,
        version=version or config.dataset.version,
    )
    dataroot = nuscenes.resolve_root(cfg)
    refuse_inside(out, [dataroot])
    if render is not None:
        refuse_inside(render, [dataroot], what="--render")
    refs = nuscenes.list_scans(cfg, eval_set, labels=False)  # the official scenes of the eval set
    expected = {nuscenes.sample_data_token(r.scan_id): nuscenes.point_count(r.points) for r in refs}
    restored, sensor_info = _apply_sensor(restored, spec, log)
    writer = NuScenesSubmissionWriter(out, eval_set, SubmissionMeta(use_external=use_external), expected=expected)
    suffix = "_lidarseg.bin"
    stale = sorted(p.name for p in writer.bins.glob(f"*{suffix}") if p.name[: -len(suffix)] not in expected)
    log.print(
        f"nuScenes submission: {len(refs)} key-frame {nuscenes.LIDAR_CHANNEL} scans of {eval_set} "
        f"({cfg.version} at {dataroot}) → {out}",
        highlight=False,
    )
    tta_cfg = config.eval if run.tta else None
    tta_stats: dict[str, Any] = {}
    outputs: list[dict[str, Any]] = []
    total_points = 0
    started = time.perf_counter()
    for i, ref in enumerate(refs):
        token = nuscenes.sample_data_token(ref.scan_id)
        points = nuscenes.read_nuscenes_scan(ScanRef(ref.scan_id, ref.points, None)).points
        pred, _ = _predict(restored, points, ref.scan_id, str(ref.points), run.amp, tta_cfg, tta_stats)
        target = writer.add(token, pred)
        if render is not None:
            render_bev(points, pred, labels.palette or (), render / f"{token}.png")
        total_points += int(pred.shape[0])
        outputs.append({"scan": ref.scan_id, "token": token, "input": str(ref.points), "output": str(target),
                        "points": int(pred.shape[0])})  # fmt: skip
        _progress(log, as_json, i + 1, len(refs), ref.scan_id, int(pred.shape[0]), started)
    writer.finish()
    seconds = time.perf_counter() - started
    if stale:
        log.print(
            f"warning: {writer.bins} also holds {len(stale)} file(s) of scans outside {eval_set} (e.g. {stale[0]}); "
            "remove them before submitting",
            highlight=False,
        )
    log.print(f"{len(refs)} scans in {seconds:.2f}s → {out / eval_set / 'submission.json'}", highlight=False)
    if as_json:
        emit_json(
            SCHEMA,
            {
                **_summary(restored, len(refs), total_points, seconds, render, sensor_info),
                "out": str(out),
                "format": "nuscenes",
                "submission": str(out),
                "nuscenes": {
                    "eval_set": eval_set,
                    "version": cfg.version,
                    "dataroot": str(dataroot),
                    "meta": writer.meta,
                    "submission_json": str(out / eval_set / "submission.json"),
                },
                "outputs": outputs,
            },
        )


# --------------------------------------------------------------------------------------------------
# shared steps


def _apply_sensor(restored: Restored, spec: SensorSpec | None, log: Console) -> tuple[Restored, dict[str, Any] | None]:
    """Rebuild a range-view model for ``--sensor``'s beams and vertical FoV (same weights); others: a note."""
    if spec is None:
        return restored, None
    from lidarseg_cli.engine.build import build_model
    from lidarseg_cli.errors import ConfigError
    from lidarseg_cli.io.sensors import SensorConfig
    from lidarseg_cli.models import get_family
    from lidarseg_cli.models.api import capabilities_of

    config = restored.config
    family = config.model.family
    representation = get_family(family).representation
    if representation != "range":
        log.print(
            f"note: --sensor {spec.text} is ignored: {family} is a {representation} model; only range-view "
            "models (cenet, frnet) project by beams and vertical field of view",
            highlight=False,
        )
        return restored, {"applied": False, "reason": f"{family} is a {representation} model"}
    model = restored.model
    declared = capabilities_of(model).range_geometry
    if declared is None:
        raise UsageError(f"model family {family!r} does not declare its range-image geometry; --sensor cannot apply")
    trained = SensorConfig(beams=declared.beams, fov_up=declared.fov_up, fov_down=declared.fov_down)
    geometry = spec.resolve(trained)
    multiple = declared.beam_multiple
    if geometry.beams % multiple:
        raise ConfigError(
            f"--sensor {spec.text!r}: {family} needs a multiple of {multiple} beams (range-image rows), "
            f"got {geometry.beams}",
            hint=f"round the beam count up to a multiple of {multiple} and widen the field of view to match",
        )
    options = {**config.model.options, **declared.options(geometry.beams, geometry.fov_up, geometry.fov_down)}
    new_config = config.model_copy(update={"model": config.model.model_copy(update={"options": options})})
    rebuilt = build_model(new_config, restored.labels.num_classes, None)
    rebuilt.load_state_dict(model.state_dict())
    rebuilt.to(restored.device).eval()
    log.print(
        f"sensor: {geometry.beams} beams, fov ({geometry.fov_up:g}°, {geometry.fov_down:g}°) "
        f"(trained: {trained.beams}, ({trained.fov_up:g}°, {trained.fov_down:g}°))",
        highlight=False,
    )
    info = {"applied": True, **geometry.model_dump(), "trained": trained.model_dump(), "preset": spec.name}
    return dataclasses.replace(restored, config=new_config, model=rebuilt), info


def _predict(
    restored: Restored,
    points: np.ndarray,
    scan_id: str,
    path: str,
    amp: bool,
    tta_cfg: Any,
    tta_stats: dict[str, Any],
) -> tuple[np.ndarray, int]:
    """Predictions of every point, and how many had non-finite coordinates: those the model never sees,
    and they get -1 (written as 0, unlabelled; 255 in npy)."""
    import numpy as np

    from lidarseg_cli.data.batch import collate
    from lidarseg_cli.engine.evaluation import predict
    from lidarseg_cli.engine.predictions import finite_rows

    finite = finite_rows(points)
    clean = points
    if finite is not None:
        clean = np.ascontiguousarray(points[finite])
        clean[:, 3] = np.where(np.isfinite(clean[:, 3]), clean[:, 3], 0.0)
    pred = np.full(points.shape[0], -1, dtype=np.int64)
    if clean.shape[0]:
        batch = collate([{"points": clean, "labels": None, "scan_id": scan_id, "path": path}])
        out = predict(restored.model, batch, restored.device, amp, tta_cfg, tta_stats, limits=restored.config.eval)
        pred[slice(None) if finite is None else finite] = out.numpy()
    return pred, 0 if finite is None else int((~finite).sum())


def _progress(log: Console, as_json: bool, i: int, n: int, scan_id: str, points: int, started: float) -> None:
    if not as_json or i == n:
        elapsed = max(time.perf_counter() - started, 1e-9)
        log.print(f"[{i}/{n}] {scan_id}: {points} points ({i / elapsed:.2f} scans/s)", highlight=False)


def _summary(
    restored: Restored,
    scans: int,
    points: int,
    seconds: float,
    render: Path | None,
    sensor_info: dict[str, Any] | None,
) -> dict[str, Any]:
    return {
        "checkpoint": str(restored.path),
        "checkpoint_sha256": restored.sha256,
        "scans": scans,
        "points": points,
        "seconds": seconds,
        "scans_per_second": scans / seconds if seconds > 0 else float("inf"),
        "render": None if render is None else str(render),
        "sensor": sensor_info,
        "backend": restored.backend_name,
        "device": str(restored.device),
    }
