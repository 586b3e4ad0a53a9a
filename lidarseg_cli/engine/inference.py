"""The inference engine: a restored checkpoint that labels every point of a scan, for ``infer`` and the Python API.

One code path serves ``lidarseg infer`` on files, the nuScenes submission and :func:`lidarseg_cli.load`:
reading an input (SemanticKITTI ``.bin`` or any point-cloud format), the non-finite-point rule, the
``--sensor`` rebuild of range-view models, and the prediction itself (:func:`~lidarseg_cli.engine.evaluation.predict`,
with TTA, point chunks and tiling, which ``eval`` and validation use through ``confusion_over``).
``eval`` scores a split through :func:`score_split`. The command modules only parse options and print;
progress is reported through callbacks.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from lidarseg_cli.errors import DataError, UsageError

if TYPE_CHECKING:
    from torch.utils.data import Dataset

    from lidarseg_cli.config.schema import DatasetConfig, EvalConfig
    from lidarseg_cli.datasets.base import ScanRef
    from lidarseg_cli.datasets.submissions import NuScenesSubmissionWriter
    from lidarseg_cli.engine.build import LabelSpace
    from lidarseg_cli.engine.predictions import ScanInput
    from lidarseg_cli.engine.restore import Restored
    from lidarseg_cli.io.pointclouds import PointCloud
    from lidarseg_cli.io.sensors import SensorSpec
    from lidarseg_cli.metrics.confusion import ConfusionMatrix
    from lidarseg_cli.plugins import PluginRegistry

KEEP_POINTS = 20_000_000
"""Custom point clouds decoded by the up-front check are kept for prediction up to this many points in all."""

Progress = Callable[[int, int, str, int], None]
"""``(done, total, scan_id, points)`` after each predicted scan."""


# --------------------------------------------------------------------------------------------------
# the engine


@dataclasses.dataclass
class Inference:
    """A restored model and how to run it: autocast, TTA (the preset's eval section or ``None``), strictness.

    ``strict`` refuses points with NaN or infinite coordinates (exit 4) instead of labelling them
    unlabelled; ``tta_stats`` collects what the TTA views report (e.g. ``num_views``).
    """

    restored: Restored
    amp: bool = False
    tta: EvalConfig | None = None
    strict: bool = False
    tta_stats: dict[str, Any] = dataclasses.field(default_factory=dict)

    @classmethod
    def open(
        cls,
        checkpoint: Path,
        *,
        registry: PluginRegistry,
        overrides: list[str] | None = None,
        backend: str | None = None,
        device: str = "auto",
        amp: bool = False,
        tta: bool = False,
        strict: bool = False,
    ) -> Inference:
        """Restore ``checkpoint`` (with ``--set``-style ``overrides``) for inference on ``device``."""
        from lidarseg_cli.engine.restore import restore

        restored = restore(
            checkpoint, overrides=list(overrides or []), backend=backend, device=device, amp=amp, registry=registry
        )
        return cls(restored, amp=amp, tta=restored.config.eval if tta else None, strict=strict)

    def predict(self, points: np.ndarray, scan_id: str = "points", path: str = "") -> tuple[np.ndarray, int]:
        """Train ids ``[N]`` (int64) of every point, and how many had non-finite coordinates.

        Those points are never shown to the model and get -1 (written as 0, unlabelled; 255 as train
        ids); with ``strict`` they are a DataError. Ids ``>= C`` (an ignore logit) are left as they are.
        """
        from lidarseg_cli.data.batch import collate
        from lidarseg_cli.engine.evaluation import predict

        def train_ids(clean: np.ndarray) -> np.ndarray:
            restored = self.restored
            batch = collate([{"points": clean, "labels": None, "scan_id": scan_id, "path": path}])
            out = predict(
                restored.model, batch, restored.device, self.amp, self.tta, self.tta_stats, limits=restored.config.eval
            )
            return out.numpy()

        return predict_finite(points, scan_id, self.strict, train_ids)

    @property
    def labels(self) -> LabelSpace:
        """The checkpoint's label space (classes, palette, raw-id map)."""
        return self.restored.labels

    def describe(self) -> dict[str, Any]:
        """What ``infer --json`` says about the model: checkpoint, its sha256, backend and device."""
        restored = self.restored
        return {
            "checkpoint": str(restored.path),
            "checkpoint_sha256": restored.sha256,
            "backend": restored.backend_name,
            "device": str(restored.device),
        }

    def with_sensor(self, spec: SensorSpec | None) -> SensorResult:
        """This engine with its range-view model rebuilt for ``spec`` (see :func:`apply_sensor`)."""
        result = apply_sensor(self.restored, spec)
        self.restored = result.restored
        return result


@dataclasses.dataclass
class SplitScore:
    """``eval`` of one split: the confusion matrix over all its points, the time, and what TTA cost."""

    confusion: ConfusionMatrix
    seconds: float
    tta_views: int
    tta_time_multiple: float | None
    """How many times longer a TTA prediction takes than a plain one (first batch); None without TTA."""


def open_split(restored: Restored, split: str) -> Dataset[Any]:
    """The scans of ``split`` of the checkpoint's data set (the synthetic one is generated on first use)."""
    from lidarseg_cli.engine.build import build_split, ensure_data

    ensure_data(restored.config.dataset)
    return build_split(restored.config.dataset, split, registry=restored.registry)


def score_split(engine: Inference, dataset: Dataset[Any]) -> SplitScore:
    """Score ``dataset`` as ``lidarseg eval`` does: the same predictions (TTA, chunks, tiles) as ``infer``."""
    from lidarseg_cli.engine.evaluation import confusion_over, tta_time_multiple
    from lidarseg_cli.engine.loader import eval_loader

    restored = engine.restored
    config, labels = restored.config, restored.labels
    multiple = None
    if engine.tta is not None:
        first = next(iter(eval_loader(dataset, batch_size=config.eval.batch_size)))
        multiple = tta_time_multiple(restored.model, first, restored.device, engine.amp, engine.tta)
    started = time.perf_counter()
    confusion = confusion_over(
        restored.model,
        eval_loader(dataset, batch_size=config.eval.batch_size),
        num_classes=labels.num_classes,
        ignore_index=labels.ignore_index,
        device=restored.device,
        amp=engine.amp,
        tta=engine.tta,
        stats=engine.tta_stats,
        limits=config.eval,
    )
    seconds = time.perf_counter() - started
    return SplitScore(confusion, seconds, int(engine.tta_stats.get("num_views", 1)), multiple)


def check_points(points: Any) -> np.ndarray:
    """``points`` as a float32 ``(N, 4)`` array (x, y, z, intensity in [0, 1]); UsageError otherwise."""
    array = np.asarray(points)
    if array.ndim != 2 or array.shape[1] != 4:
        raise UsageError(
            f"points must be an (N, 4) array of x, y, z, intensity; got shape {array.shape}",
            hint="stack the columns, e.g. np.column_stack([x, y, z, intensity])",
        )
    if not np.issubdtype(array.dtype, np.number) or np.iscomplexobj(array):
        raise UsageError(f"points must be real numbers; got dtype {array.dtype}")
    return np.ascontiguousarray(array, dtype=np.float32)


def predict_finite(
    points: Any, scan_id: str, strict: bool, train_ids: Callable[[np.ndarray], np.ndarray]
) -> tuple[np.ndarray, int]:
    """Train ids ``[N]`` (int64) of ``points`` from ``train_ids`` run on the finite ones only, and their count.

    Points with NaN or infinite coordinates are never shown to the model and get -1 (written as 0,
    unlabelled; 255 as train ids); with ``strict`` they are a DataError. A NaN intensity of a finite
    point becomes 0. The rule of every engine (PyTorch checkpoints and exported files alike).
    """
    from lidarseg_cli.engine.predictions import finite_rows

    points = check_points(points)
    finite = finite_rows(points)
    clean = points
    if finite is not None:
        if strict:
            raise DataError(
                f"{scan_id} has {int((~finite).sum())} point(s) with NaN or infinite coordinates",
                hint="drop strict to label them 0 (unlabelled)",
            )
        clean = np.ascontiguousarray(points[finite])
        clean[:, 3] = np.where(np.isfinite(clean[:, 3]), clean[:, 3], 0.0)
    pred = np.full(points.shape[0], -1, dtype=np.int64)
    if clean.shape[0]:
        pred[slice(None) if finite is None else finite] = train_ids(clean)
    return pred, 0 if finite is None else int((~finite).sum())


# --------------------------------------------------------------------------------------------------
# inputs


@dataclasses.dataclass(frozen=True)
class ScanPoints:
    """The points of one input, and for point clouds where their intensity came from and its scale."""

    points: np.ndarray
    intensity_field: str | None = None
    intensity_scale: float | None = None
    custom: bool = False


def read_cloud(scan: ScanInput, strict: bool) -> PointCloud:
    """Decode a custom point cloud (one-line DataError, exit 4, for a malformed or empty file)."""
    from lidarseg_cli.io.pointclouds import read_pointcloud

    cloud = read_pointcloud(scan.path, allow_nonfinite=not strict)
    if len(cloud) == 0:
        raise DataError(f"point cloud {scan.path} has no points", hint="remove it from the inputs")
    return cloud


def check_clouds(scans: list[ScanInput], strict: bool) -> dict[int, PointCloud]:
    """Decode every custom point cloud before anything is written (one-line DataError, exit 4).

    Returns the decoded clouds by input position, as many as fit in :data:`KEEP_POINTS` (the rest are
    read again when predicted).
    """
    kept: dict[int, PointCloud] = {}
    budget = KEEP_POINTS
    for i, scan in enumerate(scans):
        if scan.custom:
            cloud = read_cloud(scan, strict)
            if len(cloud) <= budget:
                kept[i] = cloud
                budget -= len(cloud)
    return kept


def read_scan(scan: ScanInput, strict: bool, cloud: PointCloud | None = None) -> ScanPoints:
    """The points of ``scan``: a SemanticKITTI ``.bin``, or a point cloud (``cloud`` if already decoded)."""
    from lidarseg_cli.datasets.base import ScanRef, read_kitti_scan

    if scan.custom:
        cloud = cloud if cloud is not None else read_cloud(scan, strict)
        return ScanPoints(cloud.points, cloud.intensity_field, cloud.intensity_scale, custom=True)
    return ScanPoints(read_kitti_scan(ScanRef(scan.scan_id, scan.path, None), allow_nonfinite=not strict).points)


# --------------------------------------------------------------------------------------------------
# --sensor


@dataclasses.dataclass(frozen=True)
class SensorNote:
    """What ``--sensor`` did: ``info`` for the JSON summary, ``message`` for stderr (None: nothing)."""

    info: dict[str, Any] | None
    message: str | None


@dataclasses.dataclass(frozen=True)
class SensorResult(SensorNote):
    """The model after ``--sensor`` (``restored``), and what was done."""

    restored: Restored


def apply_sensor(restored: Restored, spec: SensorSpec | None) -> SensorResult:
    """Rebuild a range-view model for ``spec``'s beams and vertical FoV (same weights); others: a note.

    The geometry comes from the segmentor's declared ``range_geometry`` capability, never from probing.
    """
    if spec is None:
        return SensorResult(None, None, restored)
    from lidarseg_cli.engine.build import build_model
    from lidarseg_cli.errors import ConfigError
    from lidarseg_cli.io.sensors import SensorConfig
    from lidarseg_cli.models import get_family
    from lidarseg_cli.models.api import capabilities_of

    config = restored.config
    family = config.model.family
    representation = get_family(family, restored.registry).representation
    if representation != "range":
        note = (
            f"note: --sensor {spec.text} is ignored: {family} is a {representation} model; only range-view "
            "models (cenet, frnet) project by beams and vertical field of view"
        )
        return SensorResult({"applied": False, "reason": f"{family} is a {representation} model"}, note, restored)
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
    rebuilt = build_model(new_config, restored.labels.num_classes, None, registry=restored.registry)
    rebuilt.load_state_dict(model.state_dict())
    rebuilt.to(restored.device).eval()
    message = (
        f"sensor: {geometry.beams} beams, fov ({geometry.fov_up:g}°, {geometry.fov_down:g}°) "
        f"(trained: {trained.beams}, ({trained.fov_up:g}°, {trained.fov_down:g}°))"
    )
    info = {"applied": True, **geometry.model_dump(), "trained": trained.model_dump(), "preset": spec.name}
    return SensorResult(info, message, dataclasses.replace(restored, config=new_config, model=rebuilt))


# --------------------------------------------------------------------------------------------------
# files and sequences


@dataclasses.dataclass
class FilesResult:
    """What a run over files wrote: one entry per scan, the totals and the submission zip."""

    outputs: list[dict[str, Any]]
    points: int
    nonfinite_points: int
    nonfinite_scans: int
    seconds: float
    submission: Path | None


@dataclasses.dataclass
class FilesPlan:
    """Where each scan's prediction, render and the submission zip go, all checked before anything is read."""

    scans: list[ScanInput]
    targets: list[Path]
    renders: list[Path]
    submission_out: Path | None
    clouds: dict[int, PointCloud]


def plan_files(
    inputs: list[Path], out: Path | None, fmt: str, submission: str | None, render: Path | None, strict: bool
) -> FilesPlan:
    """Expand ``inputs`` and check every output and point cloud up front (one-line errors, nothing written).

    An output never replaces an input or a file that is not an earlier prediction; malformed point
    clouds stop the run before the first prediction (they are decoded here, see :func:`check_clouds`).
    """
    from lidarseg_cli.engine.predictions import check_targets, expand_inputs, prediction_path, refuse_overwrites

    scans = expand_inputs(inputs)
    targets = [prediction_path(out, s, fmt) for s in scans]
    check_targets(scans, targets)
    renders = [] if render is None else [render / render_name(s) for s in scans]
    submission_out = None if submission is None else (out or Path("predictions"))
    zip_target = [] if submission_out is None else [submission_out / "submission.zip"]
    refuse_overwrites([*targets, *renders, *zip_target])
    if submission is not None and not any(s.sequence is not None for s in scans):
        raise UsageError("a submission needs sequence inputs (…/sequences/SS)", hint="pass sequence folders")
    return FilesPlan(scans, targets, renders, submission_out, check_clouds(scans, strict))


def check_outputs(labels: LabelSpace, fmt: str, render: bool) -> None:
    """UsageError when the checkpoint's label space cannot give ``fmt`` (raw ids) or a render (a palette)."""
    if fmt == "label" and labels.train_to_raw is None:
        raise UsageError(f"data set {labels.name!r} has no raw-id inverse map", hint="use --format npy")
    if render and labels.palette is None:
        raise UsageError(f"data set {labels.name!r} has no colour palette to render with")


def render_name(scan: ScanInput) -> str:
    """File name of a scan's BEV render."""
    return f"{scan.sequence}_{scan.frame}.png" if scan.sequence is not None else f"{scan.frame}.png"


def predict_files(
    engine: Inference,
    plan: FilesPlan,
    fmt: str,
    on_scan: Progress | None = None,
    on_prediction: Callable[[str, np.ndarray, np.ndarray], Any] | None = None,
) -> FilesResult:
    """Predict the scans of ``plan`` into its targets (``label`` raw ids or ``npy`` train ids), renders and zip.

    Every output is recorded in its folder's manifest before anything is written. ``on_prediction(scan_id,
    points, train_ids)`` sees every scan's prediction (``-1`` for non-finite points), e.g. for a recording.
    """
    from lidarseg_cli.engine.predictions import encode_labels, record_outputs, render_bev, write_submission
    from lidarseg_cli.io.atomic import write_bytes_atomic

    labels = engine.restored.labels
    scans, targets, renders, submission_out = plan.scans, plan.targets, plan.renders, plan.submission_out
    clouds = plan.clouds  # each decoded cloud is popped, so released, once predicted
    zip_target = [] if submission_out is None else [submission_out / "submission.zip"]
    outputs: list[dict[str, Any]] = []
    label_files: list[tuple[str, str, Path]] = []
    total_points = nonfinite_points = nonfinite_scans = 0
    record_outputs([*targets, *renders, *zip_target])
    started = time.perf_counter()
    for i, (scan, target) in enumerate(zip(scans, targets, strict=True)):
        entry: dict[str, Any] = {"scan": scan.scan_id, "input": str(scan.path), "format": scan.format}
        read = read_scan(scan, engine.strict, clouds.pop(i, None))
        if read.custom:
            entry.update(intensity_field=read.intensity_field, intensity_scale=read.intensity_scale)
        pred, skipped = engine.predict(read.points, scan.scan_id, str(scan.path))
        if skipped:
            entry["nonfinite_points"] = skipped
            nonfinite_points += skipped
            nonfinite_scans += 1
        data = encode_labels(pred, fmt, labels.train_to_raw or (), labels.num_classes, labels.ignore_index)
        write_bytes_atomic(target, data)
        if fmt == "label" and scan.sequence is not None:
            label_files.append((scan.sequence, scan.frame, target))
        if renders:
            keep = pred >= 0
            render_bev(read.points[keep], pred[keep], labels.palette or (), renders[i])
        if on_prediction is not None:
            on_prediction(scan.scan_id, read.points, pred)
        total_points += int(pred.shape[0])
        outputs.append({**entry, "output": str(target), "points": int(pred.shape[0])})
        if on_scan is not None:
            on_scan(i + 1, len(scans), scan.scan_id, int(pred.shape[0]))
    seconds = time.perf_counter() - started
    zip_path = None if submission_out is None else write_submission(submission_out, label_files)
    return FilesResult(outputs, total_points, nonfinite_points, nonfinite_scans, seconds, zip_path)


# --------------------------------------------------------------------------------------------------
# nuScenes submissions


def check_nuscenes_checkpoint(restored: Restored) -> None:
    """UsageError unless the checkpoint was trained on nuScenes' 16 classes."""
    from lidarseg_cli.datasets import nuscenes

    labels = restored.labels
    if labels.name != nuscenes.INFO.name or labels.num_classes != len(nuscenes.CLASS_NAMES):
        raise UsageError(
            f"a nuScenes submission needs a checkpoint trained on nuscenes (16 classes); this one was trained on "
            f"{labels.name!r} ({labels.num_classes} classes)",
            hint="pass a checkpoint of a nuScenes preset",
        )


def list_nuscenes(
    restored: Restored, out: Path, eval_set: str, root: Path | None, version: str | None, render: Path | None
) -> tuple[DatasetConfig, Path, list[ScanRef]]:
    """The data set, dataroot and official key-frame scans of ``eval_set``; refuses outputs inside the data."""
    from lidarseg_cli.config.schema import DatasetConfig
    from lidarseg_cli.datasets import nuscenes
    from lidarseg_cli.engine.predictions import refuse_inside

    config = restored.config
    trained = nuscenes.NuScenesOptions.of(config.dataset)
    cfg = DatasetConfig(
        name="nuscenes",
        root=str(root) if root is not None else config.dataset.root,
        version=version or trained.version,
    )
    dataroot = nuscenes.resolve_root(cfg)
    refuse_inside(out, [dataroot])
    if render is not None:
        refuse_inside(render, [dataroot], what="--render")
    return cfg, dataroot, nuscenes.list_scans(cfg, eval_set, labels=False)


def open_nuscenes_writer(
    out: Path, eval_set: str, refs: list[ScanRef], use_external: bool
) -> tuple[NuScenesSubmissionWriter, list[str]]:
    """The submission writer of ``refs`` (it checks every scan's point count) and the stale files it found."""
    from lidarseg_cli.datasets import nuscenes
    from lidarseg_cli.datasets.submissions import NuScenesSubmissionWriter, SubmissionMeta

    expected = {nuscenes.sample_data_token(r.scan_id): nuscenes.point_count(r.points) for r in refs}
    writer = NuScenesSubmissionWriter(out, eval_set, SubmissionMeta(use_external=use_external), expected=expected)
    suffix = "_lidarseg.bin"
    stale = sorted(p.name for p in writer.bins.glob(f"*{suffix}") if p.name[: -len(suffix)] not in expected)
    return writer, stale


def predict_nuscenes(
    engine: Inference,
    refs: list[ScanRef],
    writer: NuScenesSubmissionWriter,
    render: Path | None,
    on_scan: Progress | None = None,
) -> tuple[list[dict[str, Any]], int, float]:
    """Predict every scan of ``refs`` into ``writer`` (then finished); the outputs, points and seconds."""
    from lidarseg_cli.datasets import nuscenes
    from lidarseg_cli.datasets.base import ScanRef
    from lidarseg_cli.engine.predictions import render_bev

    palette = engine.restored.labels.palette or ()
    outputs: list[dict[str, Any]] = []
    total_points = 0
    started = time.perf_counter()
    for i, ref in enumerate(refs):
        token = nuscenes.sample_data_token(ref.scan_id)
        points = nuscenes.read_nuscenes_scan(ScanRef(ref.scan_id, ref.points, None)).points
        pred, _ = engine.predict(points, ref.scan_id, str(ref.points))
        target = writer.add(token, pred)
        if render is not None:
            render_bev(points, pred, palette, render / f"{token}.png")
        total_points += int(pred.shape[0])
        outputs.append({"scan": ref.scan_id, "token": token, "input": str(ref.points), "output": str(target),
                        "points": int(pred.shape[0])})  # fmt: skip
        if on_scan is not None:
            on_scan(i + 1, len(refs), ref.scan_id, int(pred.shape[0]))
    writer.finish()
    return outputs, total_points, time.perf_counter() - started
