"""Writing predictions: official ``.label`` files, ``.npy`` train ids, submission zips, BEV renders."""

from __future__ import annotations

import io
import json
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lidarseg_cli.errors import DataError, UsageError
from lidarseg_cli.io.atomic import replacing, write_bytes_atomic
from lidarseg_cli.io.pointclouds import FORMATS as POINTCLOUD_FORMATS
from lidarseg_cli.io.pointclouds import labels_path

KITTI = "kitti"
"""``ScanInput.format`` of a SemanticKITTI ``.bin`` (float32 x 4), read by the data set reader."""


@dataclass(frozen=True)
class ScanInput:
    """One scan to predict: its file, and its sequence and frame when it sits in a sequence folder.

    ``format`` is :data:`KITTI` for ``.bin`` scans, else the :func:`~lidarseg_cli.io.read_pointcloud`
    format (``pcd``, ``ply``, ``npy``, ``npz``, ``las``, ``bin`` for nuScenes ``*.pcd.bin``).
    """

    path: Path
    sequence: str | None
    frame: str
    format: str = KITTI

    @property
    def scan_id(self) -> str:
        return f"{self.sequence}/{self.frame}" if self.sequence is not None else self.frame

    @property
    def custom(self) -> bool:
        """A user point cloud read with ``read_pointcloud`` (not a SemanticKITTI ``.bin``)."""
        return self.format != KITTI


def _sequence_of(bin_path: Path) -> str | None:
    """``SS`` for ``ROOT/sequences/SS/velodyne/NNNNNN.bin``."""
    velodyne = bin_path.parent
    seq = velodyne.parent
    if velodyne.name == "velodyne" and seq.parent.name == "sequences":
        return seq.name
    return None


def _file_input(item: Path) -> ScanInput:
    name = item.name.lower()
    if name.endswith(".pcd.bin"):  # nuScenes float32 x 5, read (and its intensity scaled) by read_pointcloud
        return ScanInput(item, None, item.name[: -len(".pcd.bin")], "bin")
    if item.suffix.lower() == ".bin":
        return ScanInput(item, _sequence_of(item.resolve()), item.stem)
    fmt = POINTCLOUD_FORMATS.get(item.suffix.lower())
    if fmt is None:
        raise UsageError(
            f"input {item} is not a supported scan or point-cloud file (suffix {item.suffix or 'none'})",
            hint=f"pass {', '.join(sorted(POINTCLOUD_FORMATS))} files or SemanticKITTI sequences/SS folders",
        )
    return ScanInput(item, None, item.stem, fmt)


def expand_inputs(inputs: list[Path]) -> list[ScanInput]:
    """Scan and point-cloud files, ``sequences/SS`` folders and data set roots (with ``sequences/``) → scans."""
    scans: list[ScanInput] = []
    for item in inputs:
        if item.is_file():
            scans.append(_file_input(item))
        elif item.is_dir():
            if (item / "velodyne").is_dir():
                seq_dirs = [item]
            elif (item / "sequences").is_dir():
                seq_dirs = sorted(p for p in (item / "sequences").iterdir() if (p / "velodyne").is_dir())
            else:
                raise UsageError(
                    f"input folder {item} is neither a sequence (with velodyne/) nor a data set root (with sequences/)",
                    hint="pass e.g. ROOT/sequences/08, or the point-cloud files themselves (e.g. DIR/*.pcd)",
                )
            for seq_dir in seq_dirs:
                files = sorted((seq_dir / "velodyne").glob("*.bin"))
                if not files:
                    raise DataError(f"sequence folder {seq_dir} has no velodyne/*.bin scans")
                scans.extend(ScanInput(f, seq_dir.name, f.stem) for f in files)
        else:
            raise UsageError(f"input {item} does not exist", hint="check the path")
    if not scans:
        raise UsageError("no scans to predict", hint="pass scan or point-cloud files, or sequence folders")
    return scans


def refuse_inside(out: Path, roots: list[Path], what: str = "--out") -> None:
    """Never write into the user's data: refuse an output folder inside an input data set root."""
    target = out.expanduser().resolve()
    for root in roots:
        root = root.expanduser().resolve()
        if target == root or target.is_relative_to(root):
            raise UsageError(
                f"{what} {out} is inside the input data set {root}; refusing to write into your data",
                hint="pass an --out folder outside the data set",
            )


def prediction_path(out: Path | None, scan: ScanInput, fmt: str) -> Path:
    """Where a scan's prediction goes.

    Sequence scans: ``OUT/sequences/SS/predictions/NNNNNN.label`` (the official layout); loose ``.bin``
    files: ``OUT/<stem>.label`` (``.npy``); custom point clouds: ``<stem>.label`` / ``<stem>.labels.npy``
    next to the input, or in ``OUT`` when it is given (``out=None`` means "not given").
    """
    if scan.custom:
        name = labels_path(scan.path, "label" if fmt == "label" else "npy")
        return name if out is None else out / name.name
    base = Path("predictions") if out is None else out
    suffix = ".label" if fmt == "label" else ".npy"
    if scan.sequence is not None:
        return base / "sequences" / scan.sequence / "predictions" / f"{scan.frame}{suffix}"
    return base / f"{scan.frame}{suffix}"


def check_targets(scans: list[ScanInput], targets: list[Path]) -> None:
    """UsageError when two inputs would write the same file, or a prediction would overwrite an input."""
    inputs = {s.path.expanduser().resolve() for s in scans}
    seen: dict[Path, Path] = {}
    for scan, target in zip(scans, targets, strict=True):
        key = target.expanduser().resolve()
        if key in inputs:
            raise UsageError(
                f"the prediction of {scan.path} would overwrite the input {target}",
                hint="rename the input or pass --out DIR",
            )
        if key in seen:
            raise UsageError(
                f"inputs {seen[key]} and {scan.path} would both write {target}",
                hint="give the inputs distinct names, or predict them in separate runs with different --out",
            )
        seen[key] = scan.path


PREDICTIONS_MANIFEST = ".lidarseg-predictions.json"
"""Per output folder: the names of the files ``lidarseg infer`` wrote there (earlier predictions it may replace)."""


def check_output_folder(folder: Path | None, what: str = "--out") -> None:
    """UsageError (exit 2) when ``folder`` is, or lies below, an existing file rather than a folder."""
    if folder is None:
        return
    for path in (folder, *folder.parents):
        if path.exists():
            if not path.is_dir():
                where = "is a file" if path == folder else f"lies below the file {path}"
                raise UsageError(f"{what} {folder} {where}, not a folder", hint=f"pass a folder to {what}")
            return


def _written_here(folder: Path) -> set[str]:
    try:
        names = json.loads((folder / PREDICTIONS_MANIFEST).read_text())["files"]
    except (OSError, ValueError, KeyError, TypeError):
        return set()
    return {str(n) for n in names} if isinstance(names, list) else set()


def refuse_overwrites(targets: list[Path]) -> None:
    """UsageError when an output would replace an existing file that is not an earlier prediction.

    Earlier predictions are the files a previous ``infer`` recorded in its folder's
    :data:`PREDICTIONS_MANIFEST`; anything else (ground-truth labels beside the scans, the user's own
    files) is never replaced. Inputs are guarded by :func:`check_targets`.
    """
    known: dict[Path, set[str]] = {}
    for target in targets:
        if not (target.exists() or target.is_symlink()):
            continue
        folder = target.parent.resolve()
        if folder not in known:
            known[folder] = _written_here(folder)
        if target.name not in known[folder]:
            raise UsageError(
                f"{target} exists and is not an earlier lidarseg prediction; refusing to replace it",
                hint="move it away, or pass another --out folder",
            )


def record_outputs(targets: list[Path]) -> None:
    """Add ``targets`` to their folders' manifests (before they are written, so a killed run can rerun)."""
    by_folder: dict[Path, set[str]] = {}
    for target in targets:
        by_folder.setdefault(target.parent, set()).add(target.name)
    for folder, names in by_folder.items():
        folder.mkdir(parents=True, exist_ok=True)
        files = sorted(_written_here(folder) | names)
        write_bytes_atomic(folder / PREDICTIONS_MANIFEST, json.dumps({"files": files}, indent=0).encode())


def finite_rows(points: np.ndarray) -> np.ndarray | None:
    """Mask of the points with finite coordinates, or None when all are (the common case)."""
    finite = np.isfinite(points[:, :3]).all(axis=1)
    return None if finite.all() else finite


def encode_labels(pred: np.ndarray, fmt: str, train_to_raw: tuple[int, ...], num_classes: int, ignore: int) -> bytes:
    """File bytes of one prediction: ``label`` = uint32 raw ids; ``npy`` = uint8 train ids (``ignore`` outside)."""
    if fmt == "label":
        return to_raw_labels(pred, train_to_raw).tobytes()
    buf = io.BytesIO()
    np.save(buf, to_train_ids(pred, num_classes, ignore))
    return buf.getvalue()


def to_train_ids(pred: np.ndarray, num_classes: int, ignore: int) -> np.ndarray:
    """Predictions → uint8 train ids, ``ignore`` for points outside ``0..num_classes-1`` (non-finite: -1)."""
    pred = np.asarray(pred, dtype=np.int64)
    return np.where((pred >= 0) & (pred < num_classes), pred, ignore).astype(np.uint8)


def to_raw_labels(pred: np.ndarray, train_to_raw: tuple[int, ...]) -> np.ndarray:
    """Train ids → uint32 raw ids via the official inverse map (out-of-range ids → 0, unlabelled)."""
    lut = np.asarray(train_to_raw, dtype=np.uint32)
    pred = np.asarray(pred, dtype=np.int64)
    inside = (pred >= 0) & (pred < lut.size)
    raw = np.zeros(pred.shape, dtype=np.uint32)
    raw[inside] = lut[pred[inside]]
    return raw


def write_submission(out: Path, files: list[tuple[str, str, Path]]) -> Path:
    """``OUT/submission.zip`` with explicit directory entries (``validate_submission.py`` layout).

    ``files`` are ``(sequence, frame, label_path)``.
    """
    target = out / "submission.zip"
    sequences = sorted({seq for seq, _, _ in files})
    with replacing(target) as tmp, zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        zf.writestr(zipfile.ZipInfo("sequences/"), b"")
        for seq in sequences:
            zf.writestr(zipfile.ZipInfo(f"sequences/{seq}/"), b"")
            zf.writestr(zipfile.ZipInfo(f"sequences/{seq}/predictions/"), b"")
            for _, frame, path in sorted(f for f in files if f[0] == seq):
                zf.write(path, f"sequences/{seq}/predictions/{frame}.label")
    return target


def render_bev(
    points: np.ndarray,
    pred: np.ndarray,
    palette: tuple[tuple[int, int, int], ...],
    path: Path,
    *,
    extent: float = 50.0,
    size: int = 800,
) -> None:
    """A bird's-eye-view PNG (±``extent`` m, x up, y left) coloured by predicted class."""
    from PIL import Image

    colours = np.zeros((len(palette) + 1, 3), dtype=np.uint8)
    colours[: len(palette)] = np.asarray(palette, dtype=np.uint8)
    colours[-1] = (128, 128, 128)  # predictions outside the classes
    cls = np.where((pred >= 0) & (pred < len(palette)), pred, len(palette))
    scale = size / (2 * extent)
    row = ((extent - points[:, 0]) * scale).astype(np.int64)
    col = ((extent - points[:, 1]) * scale).astype(np.int64)
    keep = (row >= 0) & (row < size) & (col >= 0) & (col < size)
    order = np.argsort(points[keep, 2], kind="stable")  # higher points drawn last (on top)
    image = np.zeros((size, size, 3), dtype=np.uint8)
    image[row[keep][order], col[keep][order]] = colours[cls[keep][order]]
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(image).save(path)
