"""Writing predictions: official ``.label`` files, ``.npy`` train ids, submission zips, BEV renders."""

from __future__ import annotations

import os
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lidarseg_cli.errors import DataError, UsageError


@dataclass(frozen=True)
class ScanInput:
    """One scan to predict: its file, and its sequence and frame when it sits in a sequence folder."""

    path: Path
    sequence: str | None
    frame: str
    dataset_root: Path

    @property
    def scan_id(self) -> str:
        return f"{self.sequence}/{self.frame}" if self.sequence is not None else self.frame


def _sequence_of(bin_path: Path) -> tuple[str, Path] | None:
    """``(SS, ROOT)`` for ``ROOT/sequences/SS/velodyne/NNNNNN.bin``."""
    velodyne = bin_path.parent
    seq = velodyne.parent
    if velodyne.name == "velodyne" and seq.parent.name == "sequences":
        return seq.name, seq.parent.parent
    return None


def expand_inputs(inputs: list[Path]) -> list[ScanInput]:
    """``.bin`` files, ``sequences/SS`` folders and data set roots (containing ``sequences/``) → scans."""
    scans: list[ScanInput] = []
    for item in inputs:
        if item.is_file():
            if item.suffix != ".bin":
                raise UsageError(f"input {item} is not a .bin scan", hint="pass .bin files or sequences/SS folders")
            seq = _sequence_of(item.resolve())
            if seq is not None:
                scans.append(ScanInput(item, seq[0], item.stem, seq[1]))
            else:
                scans.append(ScanInput(item, None, item.stem, item.resolve().parent))
        elif item.is_dir():
            if (item / "velodyne").is_dir():
                seq_dirs = [item]
            elif (item / "sequences").is_dir():
                seq_dirs = sorted(p for p in (item / "sequences").iterdir() if (p / "velodyne").is_dir())
            else:
                raise UsageError(
                    f"input folder {item} is neither a sequence (with velodyne/) nor a data set root (with sequences/)",
                    hint="pass e.g. ROOT/sequences/08",
                )
            for seq_dir in seq_dirs:
                files = sorted((seq_dir / "velodyne").glob("*.bin"))
                if not files:
                    raise DataError(f"sequence folder {seq_dir} has no velodyne/*.bin scans")
                root = seq_dir.resolve().parent.parent
                scans.extend(ScanInput(f, seq_dir.name, f.stem, root) for f in files)
        else:
            raise UsageError(f"input {item} does not exist", hint="check the path")
    if not scans:
        raise UsageError("no scans to predict", hint="pass .bin files or sequence folders")
    return scans


def refuse_inside(out: Path, roots: list[Path]) -> None:
    """Never write into the user's data: refuse an output folder inside an input data set root."""
    target = out.expanduser().resolve()
    for root in roots:
        root = root.expanduser().resolve()
        if target == root or target.is_relative_to(root):
            raise UsageError(
                f"--out {out} is inside the input data set {root}; refusing to write into your data",
                hint="pass an --out folder outside the data set",
            )


def prediction_path(out: Path, scan: ScanInput, fmt: str) -> Path:
    """Where a scan's prediction goes: the official layout for sequence scans, else ``OUT/<stem>``."""
    suffix = ".label" if fmt == "label" else ".npy"
    if scan.sequence is not None:
        return out / "sequences" / scan.sequence / "predictions" / f"{scan.frame}{suffix}"
    return out / f"{scan.frame}{suffix}"


def to_raw_labels(pred: np.ndarray, train_to_raw: tuple[int, ...]) -> np.ndarray:
    """Train ids → uint32 raw ids via the official inverse map (out-of-range ids → 0, unlabelled)."""
    lut = np.asarray(train_to_raw, dtype=np.uint32)
    pred = np.asarray(pred, dtype=np.int64)
    inside = (pred >= 0) & (pred < lut.size)
    raw = np.zeros(pred.shape, dtype=np.uint32)
    raw[inside] = lut[pred[inside]]
    return raw


def write_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file and a rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def write_submission(out: Path, files: list[tuple[str, str, Path]]) -> Path:
    """``OUT/submission.zip`` with explicit directory entries (``validate_submission.py`` layout).

    ``files`` are ``(sequence, frame, label_path)``.
    """
    target = out / "submission.zip"
    tmp = target.with_name(f".submission.zip.tmp{os.getpid()}")
    sequences = sorted({seq for seq, _, _ in files})
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        zf.writestr(zipfile.ZipInfo("sequences/"), b"")
        for seq in sequences:
            zf.writestr(zipfile.ZipInfo(f"sequences/{seq}/"), b"")
            zf.writestr(zipfile.ZipInfo(f"sequences/{seq}/predictions/"), b"")
            for _, frame, path in sorted(f for f in files if f[0] == seq):
                zf.write(path, f"sequences/{seq}/predictions/{frame}.label")
    os.replace(tmp, target)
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
    try:
        from PIL import Image
    except ImportError as exc:
        raise UsageError(
            "--render needs Pillow, which is not installed", hint="pip install 'lidarseg[viz]' (or pillow)"
        ) from exc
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
