"""The official nuScenes-lidarseg submission layout (SPEC §3).

``<out_dir>/lidarseg/<eval_set>/<sample_data token>_lidarseg.bin``: uint8 per point, the challenge
class ids 1..16 (train id + 1; 0 is the devkit's ignore class and is rejected), and
``<out_dir>/<eval_set>/submission.json`` = ``{"meta": {"use_camera", "use_lidar", "use_radar",
"use_map", "use_external"}}`` (booleans). numpy-only.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from lidarseg_cli.datasets.nuscenes import CLASS_NAMES
from lidarseg_cli.errors import DataError, UsageError
from lidarseg_cli.io.atomic import write_bytes_atomic

EVAL_SETS: tuple[str, ...] = ("train", "val", "test", "mini_train", "mini_val")
META_KEYS: tuple[str, ...] = ("use_camera", "use_lidar", "use_radar", "use_map", "use_external")


@dataclass(frozen=True)
class SubmissionMeta:
    """The modalities and resources a submission used (the devkit requires all five booleans)."""

    use_camera: bool = False
    use_lidar: bool = True
    use_radar: bool = False
    use_map: bool = False
    use_external: bool = False


def _meta_dict(meta: SubmissionMeta | Mapping[str, bool] | None) -> dict[str, bool]:
    if meta is None:
        return asdict(SubmissionMeta())
    values = asdict(meta) if isinstance(meta, SubmissionMeta) else dict(meta)
    if set(values) != set(META_KEYS):
        missing, extra = set(META_KEYS) - set(values), set(values) - set(META_KEYS)
        raise UsageError(
            f"submission meta must have exactly {', '.join(META_KEYS)}"
            + (f"; missing {', '.join(sorted(missing))}" if missing else "")
            + (f"; unknown {', '.join(sorted(extra))}" if extra else ""),
        )
    bad = [k for k, v in values.items() if not isinstance(v, bool)]
    if bad:
        raise UsageError(f"submission meta values must be booleans: {', '.join(sorted(bad))}")
    return {k: values[k] for k in META_KEYS}


def to_submission_ids(train_ids: np.ndarray, token: str = "?") -> np.ndarray:
    """Train ids 0..15 -> challenge ids 1..16 (uint8); anything else (e.g. 255) is an error."""
    arr = np.asarray(train_ids)
    if arr.ndim != 1:
        raise UsageError(f"predictions of {token} must be one label per point (1-D), got shape {arr.shape}")
    if not np.issubdtype(arr.dtype, np.integer):
        raise UsageError(f"predictions of {token} must be integer train ids, got {arr.dtype}")
    if arr.size and (arr.min() < 0 or arr.max() >= len(CLASS_NAMES)):
        raise UsageError(
            f"predictions of {token} hold ids outside 0..{len(CLASS_NAMES) - 1} (min {arr.min()}, max {arr.max()})",
            hint="a submission needs a real class for every point; take the argmax over the 16 classes",
        )
    return (arr.astype(np.int64) + 1).astype(np.uint8)


class NuScenesSubmissionWriter:
    """Write a submission scan by scan (constant memory); ``submission.json`` last, by :meth:`finish`.

    ``expected`` (token -> point count) rejects unknown tokens and wrong lengths as they come and
    missing scans at :meth:`finish`, so a folder with a ``submission.json`` is always complete.
    """

    def __init__(
        self,
        out_dir: str | os.PathLike[str],
        eval_set: str,
        meta: SubmissionMeta | Mapping[str, bool] | None = None,
        *,
        expected: Mapping[str, int] | None = None,
    ) -> None:
        if eval_set not in EVAL_SETS:
            raise UsageError(f"unknown nuScenes eval set {eval_set!r}", hint=f"use one of: {', '.join(EVAL_SETS)}")
        self.out = Path(out_dir)
        self.eval_set = eval_set
        self.meta = _meta_dict(meta)
        self.expected = None if expected is None else dict(expected)
        self.written: set[str] = set()

    @property
    def bins(self) -> Path:
        """The folder of the per-scan files, ``OUT/lidarseg/<eval_set>``."""
        return self.out / "lidarseg" / self.eval_set

    def check(self, token: str, pred: np.ndarray) -> None:
        """DataError when ``token`` is not in the eval set or ``pred`` has the wrong length."""
        if self.expected is None:
            return
        if token not in self.expected:
            raise DataError(
                f"scan {token} is not in the {self.eval_set} eval set",
                hint="predict only the key-frame LIDAR_TOP scans of the eval set",
            )
        if len(pred) != self.expected[token]:
            raise DataError(
                f"prediction of {token} has {len(pred)} labels but the scan has {self.expected[token]} points",
                hint="predict every point of the scan, in file order",
            )

    def add(self, token: str, pred: np.ndarray) -> Path:
        """Check and write one scan's train ids (0..15) atomically; returns the file."""
        self.check(token, pred)
        ids = to_submission_ids(pred, token)
        path = self.bins / f"{token}_lidarseg.bin"
        write_bytes_atomic(path, ids.tobytes())
        self.written.add(token)
        return path

    def finish(self) -> Path:
        """Check completeness and write ``OUT/<eval_set>/submission.json``; returns ``OUT``."""
        if self.expected is not None:
            missing = [t for t in self.expected if t not in self.written]
            if missing:
                raise DataError(
                    f"{len(missing)} of {len(self.expected)} scans of {self.eval_set} have no prediction "
                    f"(e.g. {missing[0]})",
                    hint="predict every key-frame LIDAR_TOP scan of the eval set",
                )
        self.bins.mkdir(parents=True, exist_ok=True)
        write_bytes_atomic(
            self.out / self.eval_set / "submission.json", json.dumps({"meta": self.meta}, indent=2).encode()
        )
        return self.out


def write_nuscenes_submission(
    out_dir: str | os.PathLike[str],
    eval_set: str,
    predictions: Mapping[str, np.ndarray],
    meta: SubmissionMeta | Mapping[str, bool] | None = None,
    *,
    expected: Mapping[str, int] | None = None,
) -> Path:
    """Write a nuScenes-lidarseg submission folder and return it (``out_dir``).

    ``predictions`` maps LIDAR_TOP sample_data tokens to per-point train ids (0..15, in the order of
    the points in the ``.pcd.bin``). ``expected`` (token -> point count, e.g. from the split's scans)
    makes the writer check that every scan of the eval set is present with the right length, which
    the devkit's ``validate_submission`` demands. Everything is checked before anything is written;
    files are written atomically, existing ones replaced. :class:`NuScenesSubmissionWriter` writes
    scan by scan instead.
    """
    writer = NuScenesSubmissionWriter(out_dir, eval_set, meta, expected=expected)
    if expected is not None:
        missing = [t for t in expected if t not in predictions]
        if missing:
            raise DataError(
                f"{len(missing)} of {len(expected)} scans of {eval_set} have no prediction (e.g. {missing[0]})",
                hint="predict every key-frame LIDAR_TOP scan of the eval set",
            )
    for token, pred in predictions.items():
        writer.check(token, pred)
        to_submission_ids(pred, token)
    for token, pred in predictions.items():
        writer.add(token, pred)
    return writer.finish()


def read_nuscenes_submission(
    out_dir: str | os.PathLike[str], eval_set: str, tokens: Iterable[str]
) -> dict[str, np.ndarray]:
    """Read back the train ids (0..15) of ``tokens`` from a submission folder; DataError on 0 or > 16."""
    bins = Path(out_dir) / "lidarseg" / eval_set
    result: dict[str, np.ndarray] = {}
    for token in tokens:
        path = bins / f"{token}_lidarseg.bin"
        try:
            ids = np.fromfile(path, dtype=np.uint8)
        except FileNotFoundError:
            raise DataError(f"submission file {path} is missing", hint="rewrite the submission") from None
        if ids.size and (ids.min() < 1 or ids.max() > len(CLASS_NAMES)):
            raise DataError(f"submission file {path} holds ids outside 1..{len(CLASS_NAMES)}", hint="rewrite it")
        result[token] = ids.astype(np.int64) - 1
    return result
