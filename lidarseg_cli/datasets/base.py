"""The dataset plugin contract and the scan reader shared by every SemanticKITTI-layout data set.

A dataset plugin is a :class:`~lidarseg_cli.datasets.spec.DatasetSpec` object registered in the
``lidarseg.datasets`` entry-point group; this module defines its parts. The toolbox only talks to a
data set through this contract: list the scans of a split, read one scan, and (generic, in
``cache``) cache and open splits. A data set also owns what is specific to it: its preset fields (a
:class:`DatasetOptions` model, validated by the data set), the options of its generated ``lidarseg
prepare NAME`` command (:class:`PrepareCommand`), its sensor (:class:`SensorDefaults`, for the
sensor-dependent augmentations), and how to get its data (``obtain``). numpy and pydantic only:
importing it never imports torch.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Protocol, TypeVar

import numpy as np
from pydantic import BaseModel, ConfigDict, ValidationError

from lidarseg_cli.config.schema import DatasetConfig
from lidarseg_cli.config.validation import first_error
from lidarseg_cli.errors import ConfigError, DataError
from lidarseg_cli.io.atomic import write_bytes_atomic

IGNORE_INDEX = 255
"""Train id of unlabelled/ignored points: the one definition (torch-free), re-exported by ``data.batch``
and ``augmentations.base``."""

API_VERSION = 1
"""Dataset plugin API implemented by this toolbox (``DatasetSpec.api_version``).

Additions that come with a default (the data set's ``options``, ``command``, ``obtain`` and
``cache_tag`` did) keep the version: an older spec stays valid. It is bumped only by a change that
would make an older toolbox misread a newer spec; a spec declaring a higher version than the
installed toolbox's is refused as incompatible (exit 6)."""

DATA_ENV = "LIDARSEG_DATA"
"""Folder holding one sub-folder per data set (``$LIDARSEG_DATA/<name>``), looked at when no root is set."""


@dataclass(frozen=True)
class SensorDefaults:
    """A data set's sensor, as the sensor-dependent augmentations need it (SPEC §4, §2).

    Declared by each data set (``DatasetInfo.sensor``); the pipeline hands it to transforms that
    take a ``sensor`` parameter, so a plugin data set gets LaserMix, PolarMix, InstanceCopy, FrustumMix
    and RangeInterpolation defaults of its own.
    """

    pitch_range: tuple[float, float]
    """LaserMix inclination range (radians, low, high)."""
    polarmix_classes: tuple[int, ...]
    """PolarMix rotate-paste classes (train ids)."""
    instance_copy_classes: tuple[int, ...]
    """InstanceCopy classes (train ids)."""
    range_height: int
    range_width: int
    """RangeInterpolation / FrustumMix range image size."""
    fov_up: float
    fov_down: float
    """Vertical field of view of the range image (degrees)."""


@dataclass(frozen=True)
class DatasetInfo:
    """Static facts about a data set's labels: what the model predicts and how it is scored.

    ``raw_to_train`` is a lookup table ``uint8 [65536]`` indexed by the raw semantic id
    (``label & 0xFFFF``); every id that is not an evaluated class maps to ``ignore_index``.
    ``train_to_raw`` is the official inverse map ``int64 [C]`` used to write predictions.
    """

    name: str
    class_names: tuple[str, ...]
    palette: np.ndarray
    ignore_index: int
    raw_to_train: np.ndarray
    train_to_raw: np.ndarray
    default_splits: dict[str, tuple[str, ...]]
    miou_convention: Literal["semantickitti", "nuscenes", "present"] = "semantickitti"
    unlabelled_splits: tuple[str, ...] = ()
    sensor: SensorDefaults | None = None
    """Defaults of the sensor-dependent augmentations; None = such transforms need explicit params."""
    api_version: int = API_VERSION

    @property
    def num_classes(self) -> int:
        return len(self.class_names)

    def map_labels(self, raw: np.ndarray) -> np.ndarray:
        """Raw uint32 label words -> train ids (uint8, ``ignore_index`` for everything not evaluated)."""
        return self.raw_to_train[np.asarray(raw, dtype=np.uint32) & 0xFFFF]

    def label_map_hash(self) -> str:
        """Digest of the raw -> train mapping; a cache built with another mapping is stale."""
        return hashlib.blake2b(np.ascontiguousarray(self.raw_to_train).tobytes(), digest_size=8).hexdigest()


@dataclass(frozen=True)
class ScanRef:
    """Where one scan lives: ``scan_id`` is ``"SS/NNNNNN"``; ``label`` is None for unlabelled splits."""

    scan_id: str
    points: Path
    label: Path | None


@dataclass
class Scan:
    """One decoded scan: points float32 [N, 4], raw uint32 label words [N] (or None), content digest."""

    ref: ScanRef
    points: np.ndarray
    raw: np.ndarray | None
    digest: str


class ScanSource(Protocol):
    """What ``DatasetSpec.open`` returns: an indexable collection of scan items (numpy arrays).

    ``labelled``: the items carry labels; ``from_cache``: they are read from a prepared cache (the
    engine reports it, and a cache-backed split needs no file checks of its own).
    """

    info: DatasetInfo
    split: str
    labelled: bool
    from_cache: bool

    def __len__(self) -> int: ...

    def __getitem__(self, index: int) -> dict[str, Any]: ...

    def scan_ids(self) -> list[str]: ...


class CachedDataset(Protocol):
    """What the generic cache (``datasets.cache``) needs of a data set: a ``DatasetSpec`` has it all.

    Declared here so that the cache depends on this module only (``spec`` imports ``cache``).
    """

    name: str
    info: DatasetInfo

    def resolve_root(self, cfg: Any) -> Path: ...

    def list_scans(self, cfg: Any, split: str) -> list[ScanRef]: ...

    def read_scan(self, ref: ScanRef) -> Scan: ...

    def cache_tag(self, cfg: Any, split: str) -> str: ...


OptionsT = TypeVar("OptionsT", bound="DatasetOptions")


LEGACY_DEFAULTS: dict[str, Any] = {
    "labels": "labels",
    "version": "v1.0-trainval",
    "synthetic": {"train_scans": 48, "val_scans": 8, "test_scans": 4, "seed": 0},
}
"""Keys that every ``[dataset]`` section had, with these defaults, before data sets owned their
options. Configs saved then (checkpoints, a run's ``config.json``) carry them for every data set; a
data set that does not declare such a key ignores it while it holds exactly this old default."""


class DatasetOptions(BaseModel):
    """Base of a data set's own preset fields: the keys of ``[dataset]`` beyond the generic ones.

    The generic keys (``name``, ``root``, ``splits``, ``voxel_size``, ``max_voxels``, ``cache``,
    ``cache_dir``) belong to :class:`~lidarseg_cli.config.schema.DatasetConfig`; every other key of
    the section is the data set's and is validated by its subclass of this model (unknown keys and
    wrong types: exit 3 naming the dotted path, e.g. ``dataset.version: Input should be a valid
    string``). A data set reads its options with ``MyOptions.of(cfg)``.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    @classmethod
    def of(cls: type[OptionsT], cfg: Any) -> OptionsT:
        """The validated options in the data-set section ``cfg`` (a ``DatasetConfig``); ConfigError otherwise."""
        given = dict(cfg.model_extra or {})
        for key, old in LEGACY_DEFAULTS.items():
            if key in given and key not in cls.model_fields and given[key] == old:
                del given[key]
        try:
            return cls.model_validate(given)
        except ValidationError as exc:
            known = ", ".join(cls.model_fields) or "none"
            raise ConfigError(
                first_error(exc, "dataset", unknown=f"unknown key for data set {cfg.name!r}"),
                hint=f"its own keys: {known}; generic keys: {', '.join(DatasetConfig.model_fields)}",
            ) from None

    @classmethod
    def field_info(cls, path: str) -> tuple[Any, Any]:
        """``(annotation, default)`` of the field at dotted ``path`` (e.g. ``synthetic.train_scans``)."""
        model: type[BaseModel] = cls
        *parents, leaf = path.split(".")
        for name in parents:
            annotation = model.model_fields[name].annotation
            assert isinstance(annotation, type) and issubclass(annotation, BaseModel), path
            model = annotation
        info = model.model_fields[leaf]
        return info, info.get_default(call_default_factory=True)


@dataclass(frozen=True)
class PrepareOption:
    """A data-set specific option of ``lidarseg prepare NAME``: a flag that sets one field of the options."""

    flag: str
    """The flag, e.g. ``--version``."""
    field: str
    """Dotted path of the option it sets, e.g. ``version`` or ``synthetic.train_scans``; type, default
    and bounds come from that field of the data set's :class:`DatasetOptions`."""
    help: str


@dataclass(frozen=True)
class PrepareCommand:
    """What ``lidarseg prepare NAME`` offers; the command is generated from this for every data set.

    Every data set's command has ``--root``, ``--cache-dir``, ``--workers``, ``--rebuild``,
    ``--verify``, ``--compression`` and ``--json``; ``splits`` adds ``--split`` (repeatable) and
    ``scope`` a per-split selection flag (``--sequences`` / ``--scenes``: comma-separated names of the
    ``--split`` at the same position); ``options`` adds the data set's own flags.
    """

    help: str
    """The command's help; its first sentence is the one-line summary in ``lidarseg prepare --help``."""
    root_help: str = "Data set root."
    splits: bool = True
    split_help: str = "Split to cache (repeatable; default: the official splits)."
    scope: str | None = "sequences"
    scope_help: str = "Comma-separated sequences of the --split at the same position (default: the official ones)."
    options: tuple[PrepareOption, ...] = ()


# ------------------------------------------------------------------------------------------------
# SemanticKITTI on-disk format, shared by the synthetic data set


def read_kitti_scan(ref: ScanRef, *, allow_nonfinite: bool = False) -> Scan:
    """Read ``.bin`` (float32 x 4) and ``.label`` (uint32) files, validating them; one-line DataError.

    ``allow_nonfinite`` keeps points with NaN/inf values (``infer`` labels them unlabelled) instead of
    refusing the scan, as preparing and training do.
    """
    try:
        pbytes = ref.points.read_bytes()
    except FileNotFoundError:
        raise DataError(f"scan file {ref.points} does not exist", hint="rerun `lidarseg prepare`") from None
    except OSError as exc:
        raise DataError(f"cannot read scan file {ref.points}: {exc.strerror}", hint="check permissions") from None
    return decode_kitti_scan(ref, pbytes, _read_label_bytes(ref), allow_nonfinite=allow_nonfinite)


def _read_label_bytes(ref: ScanRef) -> bytes | None:
    if ref.label is None:
        return None
    try:
        return ref.label.read_bytes()
    except FileNotFoundError:
        raise DataError(
            f"label file {ref.label} is missing for scan {ref.points.name}",
            hint="every velodyne/NNNNNN.bin of a labelled sequence needs labels/NNNNNN.label",
        ) from None
    except OSError as exc:
        raise DataError(f"cannot read label file {ref.label}: {exc.strerror}", hint="check permissions") from None


def decode_kitti_scan(ref: ScanRef, pbytes: bytes, lbytes: bytes | None, *, allow_nonfinite: bool = False) -> Scan:
    """Decode and validate the bytes of one scan (size, finiteness unless ``allow_nonfinite``, label count)."""
    if len(pbytes) == 0:
        raise DataError(f"scan file {ref.points} is empty (0 points)", hint="remove it or replace it with a valid scan")
    if len(pbytes) % 16:
        raise DataError(
            f"scan file {ref.points} has {len(pbytes)} bytes, not a multiple of 16 (float32 x, y, z, remission)",
            hint="the file is truncated or not a SemanticKITTI .bin; re-download or remove it",
        )
    points = np.frombuffer(pbytes, dtype=np.float32).reshape(-1, 4)
    finite = np.isfinite(points)
    if not allow_nonfinite and not finite.all():
        bad = int((~finite.all(axis=1)).sum())
        raise DataError(
            f"scan file {ref.points} has {bad} point(s) with NaN or infinite values",
            hint="the file is corrupt; re-download it or remove the scan",
        )
    digest = hashlib.blake2b(pbytes, digest_size=16)
    raw = None
    if lbytes is not None:
        if len(lbytes) % 4 or len(lbytes) // 4 != points.shape[0]:
            raise DataError(
                f"label file {ref.label} has {len(lbytes) / 4:g} labels but scan {ref.points.name} has "
                f"{points.shape[0]} points",
                hint="the label file does not belong to this scan or is truncated; re-download it",
            )
        raw = np.frombuffer(lbytes, dtype=np.uint32)
        digest.update(lbytes)
    return Scan(ref=ref, points=points, raw=raw, digest=digest.hexdigest())


def write_kitti_scan(points: np.ndarray, raw: np.ndarray | None, bin_path: Path, label_path: Path | None) -> None:
    """Write one scan in the SemanticKITTI layout (atomically: temp file + rename)."""
    write_bytes_atomic(bin_path, np.ascontiguousarray(points, dtype=np.float32).tobytes())
    if raw is not None and label_path is not None:
        write_bytes_atomic(label_path, np.ascontiguousarray(raw, dtype=np.uint32).tobytes())


def make_item(
    info: DatasetInfo,
    scan_id: str,
    path: str,
    points: np.ndarray,
    raw: np.ndarray | None,
    labels: np.ndarray | None = None,
) -> dict[str, Any]:
    """The item dict every ScanSource returns (labels mapped to train ids, int64)."""
    if raw is None:
        return {"points": points, "labels": None, "instance": None, "scan_id": scan_id, "path": path}
    if labels is None:
        labels = info.map_labels(raw)
    return {
        "points": points,
        "labels": labels.astype(np.int64),
        "instance": (raw >> 16).astype(np.int64),
        "scan_id": scan_id,
        "path": path,
    }


def default_roots(name: str) -> list[tuple[str, Path]]:
    """Where a data set is looked for when no root is configured, in order: ``$LIDARSEG_DATA/<name>``
    (when the variable is set), then ``./data/<name>`` (the layout MMDetection3D users already have)."""
    places: list[tuple[str, Path]] = []
    env = os.environ.get(DATA_ENV)
    if env:
        places.append((f"${DATA_ENV}/{name}", Path(env).expanduser() / name))
    places.append((f"./data/{name}", Path.cwd() / "data" / name))
    return places


def find_root(cfg: Any, name: str, check: Callable[[Path], Path], obtain: str) -> Path:
    """The root of data set ``name``: ``cfg.root`` (``--root`` / ``dataset.root``) when set, else the
    first existing place of :func:`default_roots`; each is validated by ``check``.

    With nothing configured and nothing found: one-line DataError (exit 4) that names every place
    looked at and ``obtain``, how to get the data (which archives, unpacked where).
    """
    if cfg.root is not None:
        return check(Path(cfg.root))
    places = default_roots(name)
    for _, path in places:
        if path.exists():
            return check(path)
    looked = ["--root / dataset.root (not set)"]
    if not os.environ.get(DATA_ENV):
        looked.append(f"${DATA_ENV}/{name} (${DATA_ENV} not set)")
    looked += [f"{label} ({path})" for label, path in places]
    raise DataError(
        f"no {name} data found; looked at {', '.join(looked)}",
        hint=f"{obtain}, or pass --root DIR / set {DATA_ENV}",
    )


def split_sequences(cfg: Any, info: DatasetInfo, split: str) -> list[str]:
    """The sequences of a split: ``cfg.splits`` when set, else the official ones; UsageError-like DataError."""
    splits: dict[str, Sequence[str]] = dict(cfg.splits) if cfg.splits else dict(info.default_splits)
    if split not in splits:
        raise DataError(
            f"data set {cfg.name!r} has no split {split!r}",
            hint=f"known splits: {', '.join(sorted(splits))}; define it in dataset.splits",
        )
    return [str(s) for s in splits[split]]
