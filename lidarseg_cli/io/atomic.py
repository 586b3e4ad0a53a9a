"""Atomic file replacement: write a temporary file beside the target, then ``os.replace`` it over the target.

A reader of the target sees the old file or the new one, never a partial write, because the rename
happens within one directory (one filesystem). A failed write leaves the old target as it was and
removes the temporary file. ``durable=True`` also fsyncs the new file before the rename and the
directory after it, so the new file survives a power cut once the call returns (checkpoints).

Standard library only: the CLI's ``--help`` path imports this module and must stay free of torch.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path

__all__ = ["fsync_dir", "fsync_file", "replacing", "temporary_path", "write_bytes_atomic"]


def temporary_path(target: Path) -> Path:
    """The temporary name for ``target``: hidden, in the same directory, unique per process."""
    return target.with_name(f".{target.name}.tmp{os.getpid()}")


def fsync_file(path: Path) -> None:
    """Flush ``path``'s bytes to stable storage (POSIX fsyncs through a read-only descriptor; Windows needs write)."""
    fd = os.open(path, os.O_RDWR if os.name == "nt" else os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_dir(directory: Path) -> None:
    """Flush a directory's entries (a rename inside it), where the platform allows it; best effort."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:  # e.g. Windows: directories cannot be opened
        return
    try:
        os.fsync(fd)
    except OSError:  # some filesystems refuse fsync on directories
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def replacing(target: Path | str, *, durable: bool = False) -> Iterator[Path]:
    """Yield a temporary path to write; on normal exit it replaces ``target``, on any exception it is removed.

    The caller creates ``target``'s directory if needed. With ``durable`` the new file is fsynced
    before the rename and the directory after it.
    """
    target = Path(target)
    tmp = temporary_path(target)
    try:
        yield tmp
        if durable:
            fsync_file(tmp)
        os.replace(tmp, target)
    except BaseException:  # also KeyboardInterrupt: never leave the temporary file behind
        tmp.unlink(missing_ok=True)
        raise
    if durable:
        fsync_dir(target.parent)


def write_bytes_atomic(path: Path, data: bytes | bytearray | memoryview, *, durable: bool = False) -> None:
    """Write ``data`` to ``path`` atomically, creating the parent directories first."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with replacing(path, durable=durable) as tmp:
        tmp.write_bytes(data)
