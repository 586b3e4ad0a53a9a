"""Checkpoints: the typed record, atomic writes, an integrity trailer, and safe (``weights_only``) loading.

:class:`CheckpointRecord` is everything a checkpoint holds; :func:`save` and :func:`load` are the
only writer and reader of its keys (the trainer, the semi-supervised supervisor, ``eval``, ``infer``
and the Python API all go through the record). :func:`save_checkpoint` / :func:`load_checkpoint`
are the file format underneath (a plain dict of weights-only-safe data).

File layout (``lidarseg.checkpoint/1``)::

    <payload: a torch.save zip archive> <trailer: 48 bytes>
    trailer = b"LSEGCKP1" + uint64 little-endian payload length + sha256(payload) (32 bytes)

A torn, truncated or altered file fails the length or checksum test and is refused before
unpickling. The payload is read with ``torch.load(..., weights_only=True)`` only, so a checkpoint
downloaded from anywhere cannot run code; hence everything inside is tensors, numbers, strings,
lists, tuples and dicts (NumPy RNG state is stored as a tensor).

Writes go to a temporary file in the target directory, are fsynced, then ``os.replace``-d over the
target (and the directory is fsynced), so a reader sees either the old or the new file, never a mix;
a failed write removes the temporary file and leaves the old target as it was
(:func:`lidarseg_cli.io.atomic.replacing` with ``durable=True``).
"""

from __future__ import annotations

import hashlib
import io
import os
import pickle
import random
import shutil
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lidarseg_cli import __version__
from lidarseg_cli.backends.base import WEIGHT_LAYOUT
from lidarseg_cli.engine.parts import LabelSpace
from lidarseg_cli.errors import DataError
from lidarseg_cli.io.atomic import replacing

FORMAT = "lidarseg.checkpoint/1"
"""Value of the ``format`` key of every checkpoint this module writes."""

MAGIC = b"LSEGCKP1"
TRAILER = struct.Struct("<8sQ32s")


def _private(path: str, flags: int) -> int:
    """``open`` opener: a new checkpoint is readable by its owner only (as ``tempfile.mkstemp`` made it)."""
    return os.open(path, flags, 0o600)


def save_checkpoint(payload: dict[str, Any], path: Path | str) -> str:
    """Write ``payload`` atomically to ``path``; returns the sha256 of the file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()
    torch.save({"format": FORMAT, **payload}, buffer)
    data = buffer.getvalue()
    trailer = TRAILER.pack(MAGIC, len(data), hashlib.sha256(data).digest())
    with replacing(path, durable=True) as tmp, open(tmp, "wb", opener=_private) as f:
        f.write(data)
        f.write(trailer)
    return hashlib.sha256(data + trailer).hexdigest()


def duplicate_checkpoint(src: Path | str, dst: Path | str) -> None:
    """Make ``dst`` the same checkpoint file as ``src``, atomically, without serialising it again.

    A hard link where the filesystem has them (the two names share the bytes until either is
    written again: every write replaces a name with a new file, never the bytes of the old one),
    otherwise a copy; either way through a temporary name ``os.replace``-d over ``dst``.
    """
    src, dst = Path(src), Path(dst)
    with replacing(dst, durable=True) as tmp:
        try:
            os.link(src, tmp)
        except OSError:  # no hard links here (e.g. FAT, some network filesystems): copy the bytes
            shutil.copyfile(src, tmp)


def file_sha256(path: Path | str) -> str:
    """sha256 of a file's bytes (recorded in evaluation protocols)."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def load_checkpoint(path: Path | str) -> dict[str, Any]:
    """Read and verify a checkpoint; raises :class:`DataError` for anything but a valid one."""
    path = Path(path)
    if not path.exists():
        raise DataError(f"checkpoint {path} does not exist", hint="check the path (train writes WORK_DIR/last.pt)")
    if path.is_dir():
        raise DataError(f"checkpoint {path} is a directory, not a file", hint="pass WORK_DIR/last.pt or best.pt")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise DataError(f"checkpoint {path} cannot be read: {exc}") from exc
    if len(data) < TRAILER.size or data[-TRAILER.size : -TRAILER.size + len(MAGIC)] != MAGIC:
        if data[:2] == b"PK" or len(data) > TRAILER.size:
            hint = "it was not written by `lidarseg train`, or it is truncated"
        else:
            hint = "the file is empty or far too short"
        raise DataError(f"{path} is not a lidarseg checkpoint", hint=hint)
    _, length, digest = TRAILER.unpack(data[-TRAILER.size :])
    payload = data[: -TRAILER.size]
    if length != len(payload):
        raise DataError(
            f"checkpoint {path} is truncated or torn ({len(payload)} payload bytes, expected {length})",
            hint="use another checkpoint (e.g. best.pt) or re-run training",
        )
    if hashlib.sha256(payload).digest() != digest:
        raise DataError(f"checkpoint {path} is corrupt (checksum mismatch)", hint="use another checkpoint")
    return _unpickle(payload, path)


def _unpickle(payload: bytes, path: Path) -> dict[str, Any]:
    try:
        obj = torch.load(io.BytesIO(payload), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        raise DataError(
            f"checkpoint {path} holds objects other than tensors and plain data; refusing to load it "
            f"(it could run code): {str(exc).splitlines()[0]}",
            hint="only load checkpoints written by lidarseg",
        ) from exc
    except (RuntimeError, EOFError, ValueError) as exc:
        raise DataError(f"checkpoint {path} cannot be read: {str(exc).splitlines()[0]}") from exc
    if not isinstance(obj, dict) or obj.get("format") != FORMAT:
        raise DataError(f"{path} is not a {FORMAT} checkpoint")
    return obj


def load_torch_file_safely(path: Path | str) -> Any:
    """``torch.load(weights_only=True)`` on a plain torch file, with the same refusals as above."""
    path = Path(path)
    return _unpickle(path.read_bytes(), path)


# -- RNG state -------------------------------------------------------------------------------------
def rng_state() -> dict[str, Any]:
    """The torch (CPU and CUDA), NumPy and Python RNG states as weights-only-safe data."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": {
            "kind": str(kind),
            "keys": torch.from_numpy(np.asarray(keys, dtype=np.uint32).astype(np.int64)),
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "cached_gaussian": float(cached),
        },
        "python": _python_state_to_plain(random.getstate()),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _python_state_to_plain(state: tuple[Any, ...]) -> list[Any]:
    version, internal, gauss = state
    return [int(version), [int(v) for v in internal], gauss]


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore the states saved by :func:`rng_state`."""
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    keys = n["keys"].numpy().astype(np.uint32)
    np.random.set_state((n["kind"], keys, n["pos"], n["has_gauss"], n["cached_gaussian"]))
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    if "cuda" in state and torch.cuda.is_available():
        cuda_states = state["cuda"]
        if len(cuda_states) == torch.cuda.device_count():
            torch.cuda.set_rng_state_all(cuda_states)


def load_state_dict_checked(module: torch.nn.Module, state_dict: dict[str, Any], path: Path | str) -> None:
    """``load_state_dict(strict=True)`` turning missing/unexpected/mis-shaped tensors into DataError."""
    try:
        module.load_state_dict(state_dict, strict=True)
    except RuntimeError as exc:
        first = " ".join(str(exc).split())[:300]
        raise DataError(f"checkpoint {path} does not fit the model: {first}") from exc


def version() -> str:
    """The toolbox version recorded in checkpoints."""
    return __version__


# -- the record ------------------------------------------------------------------------------------
TEACHER_KEY = "teacher"
"""Key of the EMA teacher's weights (semi-supervised runs)."""
SEMI_KEY = "semi"
"""Key of the labelled subset of a semi-supervised run."""
_RNG_EXTRA = ("data", "loader", "ranks")


def upgrade_config(config: dict[str, Any]) -> dict[str, Any]:
    """A stored run config as this toolbox reads it: keys added since it was written get the value that
    reproduces the old behaviour. ``dataset.grid_align`` (added with the aligned voxel grid) is 1 there:
    such a model was trained on grids that start at each scan's lowest point."""
    dataset = config.get("dataset")
    if isinstance(dataset, dict) and "grid_align" not in dataset:
        return {**config, "dataset": {**dataset, "grid_align": 1}}
    return config


@dataclass
class ModelWeights:
    """The ``model`` section: which model, for which classes, and its weights."""

    family: str
    variant: str
    num_classes: int
    class_names: list[str]
    state_dict: dict[str, Any]


@dataclass
class RngStreams:
    """One process's RNG streams: torch (CPU, CUDA), NumPy, Python and the data module's augmentation RNG."""

    process: dict[str, Any]
    """As :func:`rng_state` returns it."""
    data: dict[str, Any] | None = None
    """The bit-generator state of :func:`lidarseg_cli.data.loader.worker_rng` (main process)."""

    @classmethod
    def capture(cls) -> RngStreams:
        """This process's streams now."""
        from lidarseg_cli.data.loader import worker_rng

        return cls(rng_state(), dict(worker_rng().bit_generator.state))

    def apply(self) -> None:
        """Continue from these streams."""
        from lidarseg_cli.data.loader import worker_rng

        set_rng_state(self.process)
        if self.data is not None:
            worker_rng().bit_generator.state = self.data

    def to_dict(self) -> dict[str, Any]:
        return {**self.process, **({} if self.data is None else {"data": self.data})}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RngStreams:
        return cls({k: v for k, v in data.items() if k not in _RNG_EXTRA}, data.get("data"))


@dataclass
class TrainingState:
    """The ``state`` section: where the run stands and what resuming it needs."""

    step: int = 0
    epoch: int = 0
    total_steps: int | None = None
    optimizer: dict[str, Any] | None = None
    scheduler: dict[str, Any] | None = None
    grad_scaler: dict[str, Any] | None = None
    rng: RngStreams | None = None
    """Rank 0's (or the only process's) streams."""
    rank_rngs: list[RngStreams] | None = None
    """Every rank's streams (distributed runs)."""
    loader: dict[str, Any] | None = None
    """The data order's ``seed`` and ``step`` (informational)."""
    best_miou: float | None = None
    best_step: int | None = None
    last_loss: float | None = None
    metrics: dict[str, Any] | None = None
    world_size: int = 1

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"step": self.step, "epoch": self.epoch}
        for key in ("total_steps", "optimizer", "scheduler", "grad_scaler"):
            if getattr(self, key) is not None:
                out[key] = getattr(self, key)
        if self.rng is not None:
            rng = self.rng.to_dict()
            if self.loader is not None:
                rng["loader"] = self.loader
            if self.rank_rngs is not None:
                rng["ranks"] = [r.to_dict() for r in self.rank_rngs]
            out["rng"] = rng
        out.update(
            best_miou=self.best_miou,
            best_step=self.best_step,
            last_loss=self.last_loss,
            metrics=self.metrics,
            world_size=self.world_size,
        )
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainingState:
        rng = data.get("rng")
        ranks = rng.get("ranks") if isinstance(rng, dict) else None
        best = data.get("best_miou")
        return cls(
            step=int(data.get("step", 0)),
            epoch=int(data.get("epoch", 0)),
            total_steps=None if data.get("total_steps") is None else int(data["total_steps"]),
            optimizer=data.get("optimizer"),
            scheduler=data.get("scheduler"),
            grad_scaler=data.get("grad_scaler"),
            rng=RngStreams.from_dict(rng) if isinstance(rng, dict) else None,
            rank_rngs=[RngStreams.from_dict(r) for r in ranks] if ranks else None,
            loader=rng.get("loader") if isinstance(rng, dict) else None,
            best_miou=None if best is None else float(best),
            best_step=data.get("best_step"),
            last_loss=data.get("last_loss"),
            metrics=data.get("metrics"),
            world_size=int(data.get("world_size", 1)),
        )


@dataclass
class CheckpointRecord:
    """Everything a checkpoint holds (``lidarseg.checkpoint/1``; the keys on disk are the field names)."""

    model: ModelWeights
    config: dict[str, Any] | None
    """The run's ``RunConfig`` as a JSON dump."""
    dataset: LabelSpace | None
    backend: str = ""
    weight_layout: str = WEIGHT_LAYOUT
    preset: str = ""
    state: TrainingState = field(default_factory=TrainingState)
    teacher: dict[str, Any] | None = None
    """The EMA teacher's state dict (semi-supervised runs with a teacher)."""
    semi: dict[str, Any] | None = None
    """The labelled subset, as in ``labeled_scans.json``, plus ``eval_model``."""
    toolbox_version: str = field(default_factory=lambda: __version__)

    @property
    def labelled_indices(self) -> list[int] | None:
        """Indices of the labelled subset of a semi-supervised run (None when not recorded)."""
        found = (self.semi or {}).get("labeled_indices")
        return None if found is None else [int(i) for i in found]

    def to_payload(self) -> dict[str, Any]:
        """The on-disk dict (weights-only-safe)."""
        m = self.model
        payload: dict[str, Any] = {
            "toolbox_version": self.toolbox_version,
            "model": {
                "family": m.family,
                "variant": m.variant,
                "num_classes": m.num_classes,
                "class_names": list(m.class_names),
                "state_dict": m.state_dict,
            },
            "backend": self.backend,
            "weight_layout": self.weight_layout,
            "dataset": None if self.dataset is None else self.dataset.as_dict(),
            "preset": self.preset,
            "config": self.config,
            "state": self.state.to_dict(),
        }
        if self.semi is not None:
            payload[SEMI_KEY] = self.semi
        if self.teacher is not None:
            payload[TEACHER_KEY] = {"state_dict": self.teacher}
        return payload

    @classmethod
    def from_payload(cls, data: dict[str, Any], path: Path | str) -> CheckpointRecord:
        """The record of a dict read by :func:`load_checkpoint`; DataError for a missing or malformed section."""
        section = data.get("model")
        needed = ("family", "variant", "num_classes", "class_names", "state_dict")
        if not isinstance(section, dict) or any(k not in section for k in needed):
            raise DataError(f"checkpoint {path} has no complete model section", hint="it was not written by lidarseg")
        labels = None
        if isinstance(data.get("dataset"), dict):
            try:
                labels = LabelSpace.from_dict(data["dataset"])
            except (KeyError, TypeError, ValueError) as exc:
                raise DataError(f"checkpoint {path} has a malformed data set section: {exc}") from exc
        teacher = data.get(TEACHER_KEY)
        state = data.get("state")
        return cls(
            model=ModelWeights(
                family=str(section["family"]),
                variant=str(section["variant"]),
                num_classes=int(section["num_classes"]),
                class_names=[str(c) for c in section["class_names"]],
                state_dict=section["state_dict"],
            ),
            config=upgrade_config(data["config"]) if isinstance(data.get("config"), dict) else None,
            dataset=labels,
            backend=str(data.get("backend", "")),
            weight_layout=str(data.get("weight_layout", WEIGHT_LAYOUT)),
            preset=str(data.get("preset", "")),
            state=TrainingState.from_dict(state if isinstance(state, dict) else {}),
            teacher=teacher.get("state_dict") if isinstance(teacher, dict) else None,
            semi=data.get(SEMI_KEY) if isinstance(data.get(SEMI_KEY), dict) else None,
            toolbox_version=str(data.get("toolbox_version", "")),
        )

    def check_compatible(self, path: Path | str, *, family: str, variant: str, num_classes: int) -> None:
        """Refuse a checkpoint of another model or class count than the one asked for."""
        m = self.model
        if (m.family, m.variant) != (family, variant):
            raise DataError(
                f"checkpoint {path} holds a {m.family}/{m.variant} model, not {family}/{variant}",
                hint="use a checkpoint of the same model, or the preset it was trained with",
            )
        if m.num_classes != num_classes:
            raise DataError(
                f"checkpoint {path} was trained for {m.num_classes} classes, this run has {num_classes}",
                hint="use a checkpoint trained on the same data set",
            )


def save(record: CheckpointRecord, path: Path | str) -> str:
    """Write ``record`` atomically to ``path``; returns the sha256 of the file."""
    return save_checkpoint(record.to_payload(), path)


def load(path: Path | str) -> CheckpointRecord:
    """Read, verify (``torch.load(weights_only=True)``) and parse the checkpoint at ``path``."""
    return CheckpointRecord.from_payload(load_checkpoint(path), path)


def check_compatible(
    record: CheckpointRecord, path: Path | str, *, family: str, variant: str, num_classes: int
) -> None:
    """See :meth:`CheckpointRecord.check_compatible`."""
    record.check_compatible(path, family=family, variant=variant, num_classes=num_classes)
