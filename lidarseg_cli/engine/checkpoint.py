"""Checkpoints: atomic writes, an integrity trailer, and safe (``weights_only``) loading.

File layout (``lidarseg.checkpoint/1``)::

    <payload: a torch.save zip archive> <trailer: 48 bytes>
    trailer = b"LSEGCKP1" + uint64 little-endian payload length + sha256(payload) (32 bytes)

A torn, truncated or altered file fails the length or checksum test and is refused before
unpickling. The payload is read with ``torch.load(..., weights_only=True)`` only, so a checkpoint
downloaded from anywhere cannot run code; hence everything inside is tensors, numbers, strings,
lists, tuples and dicts (NumPy RNG state is stored as a tensor).

Writes go to a temporary file in the target directory, are fsynced, then ``os.replace``-d over the
target (and the directory is fsynced), so a reader sees either the old or the new file, never a mix.
"""

from __future__ import annotations

import hashlib
import io
import os
import pickle
import random
import struct
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lidarseg_cli import __version__
from lidarseg_cli.errors import DataError

FORMAT = "lidarseg.checkpoint/1"
"""Value of the ``format`` key of every checkpoint this module writes."""

MAGIC = b"LSEGCKP1"
TRAILER = struct.Struct("<8sQ32s")


def _fsync_dir(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:  # e.g. Windows: directories cannot be opened
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def save_checkpoint(payload: dict[str, Any], path: Path | str) -> str:
    """Write ``payload`` atomically to ``path``; returns the sha256 of the file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()
    torch.save({"format": FORMAT, **payload}, buffer)
    data = buffer.getvalue()
    trailer = TRAILER.pack(MAGIC, len(data), hashlib.sha256(data).digest())
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.write(trailer)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)
    return hashlib.sha256(data + trailer).hexdigest()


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


# -- model description -----------------------------------------------------------------------------
def model_record(ckpt: dict[str, Any], path: Path | str) -> dict[str, Any]:
    """The ``model`` section of a checkpoint, checked for the keys the engine needs."""
    model = ckpt.get("model")
    needed = ("family", "variant", "num_classes", "class_names", "state_dict")
    if not isinstance(model, dict) or any(k not in model for k in needed):
        raise DataError(f"checkpoint {path} has no complete model section", hint="it was not written by lidarseg")
    return model


def check_compatible(ckpt: dict[str, Any], path: Path | str, *, family: str, variant: str, num_classes: int) -> None:
    """Refuse a checkpoint of another model or class count than the one asked for."""
    model = model_record(ckpt, path)
    if (model["family"], model["variant"]) != (family, variant):
        raise DataError(
            f"checkpoint {path} holds a {model['family']}/{model['variant']} model, not {family}/{variant}",
            hint="use a checkpoint of the same model, or the preset it was trained with",
        )
    if int(model["num_classes"]) != num_classes:
        raise DataError(
            f"checkpoint {path} was trained for {model['num_classes']} classes, this run has {num_classes}",
            hint="use a checkpoint trained on the same data set",
        )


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
