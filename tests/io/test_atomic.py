"""``lidarseg_cli.io.atomic``: a target is replaced whole or not at all, and no temporary file stays behind."""

from __future__ import annotations

import os
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from lidarseg_cli.io import atomic


class _Boom(Exception):
    pass


def test_a_finished_block_replaces_the_target(tmp_path: Path) -> None:
    target = tmp_path / "out.bin"
    target.write_bytes(b"old")
    with atomic.replacing(target) as tmp:
        assert tmp.parent == tmp_path and tmp.name == f".out.bin.tmp{os.getpid()}"
        tmp.write_bytes(b"new")
        assert target.read_bytes() == b"old"  # nothing visible before the block ends
    assert target.read_bytes() == b"new"
    assert [p.name for p in tmp_path.iterdir()] == ["out.bin"]


def test_a_target_that_does_not_exist_yet_is_created(tmp_path: Path) -> None:
    target = tmp_path / "fresh.json"
    with atomic.replacing(target) as tmp:
        tmp.write_text("{}")
    assert target.read_text() == "{}"
    assert [p.name for p in tmp_path.iterdir()] == ["fresh.json"]


@pytest.mark.parametrize("wrote", [True, False])
def test_an_exception_keeps_the_old_target_and_removes_the_temporary_file(tmp_path: Path, wrote: bool) -> None:
    target = tmp_path / "out.bin"
    target.write_bytes(b"old bytes")
    with pytest.raises(_Boom), atomic.replacing(target, durable=True) as tmp:
        if wrote:
            tmp.write_bytes(b"half")
        raise _Boom
    assert target.read_bytes() == b"old bytes"
    assert [p.name for p in tmp_path.iterdir()] == ["out.bin"]


def test_a_failed_rename_removes_the_temporary_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def disk_full(*args: object) -> None:
        raise OSError("disk full")

    target = tmp_path / "out.bin"
    target.write_bytes(b"old")
    monkeypatch.setattr(atomic.os, "replace", disk_full)
    with pytest.raises(OSError, match="disk full"), atomic.replacing(target) as tmp:
        tmp.write_bytes(b"new")
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["out.bin"]


@pytest.mark.parametrize("durable", [True, False])
def test_durable_mode_fsyncs_the_file_and_the_directory(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, durable: bool
) -> None:
    synced: list[str] = []
    real_fsync = os.fsync

    def counting_fsync(fd: int) -> None:
        synced.append("dir" if stat.S_ISDIR(os.fstat(fd).st_mode) else "file")
        real_fsync(fd)

    monkeypatch.setattr(atomic.os, "fsync", counting_fsync)
    with atomic.replacing(tmp_path / "ckpt.pt", durable=durable) as tmp:
        tmp.write_bytes(b"weights")
        assert synced == []
    assert synced == (["file", "dir"] if durable else [])
    assert (tmp_path / "ckpt.pt").read_bytes() == b"weights"


def test_write_bytes_atomic_creates_the_parent_directories(tmp_path: Path) -> None:
    target = tmp_path / "a" / "b" / "scan.label"
    atomic.write_bytes_atomic(target, b"\x01\x00\x00\x00")
    assert target.read_bytes() == b"\x01\x00\x00\x00"
    atomic.write_bytes_atomic(target, memoryview(b"\x02\x00\x00\x00"))
    assert target.read_bytes() == b"\x02\x00\x00\x00"
    assert [p.name for p in target.parent.iterdir()] == ["scan.label"]


def test_the_module_imports_no_torch() -> None:
    code = "import sys, lidarseg_cli.io.atomic; sys.exit('torch' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], timeout=60).returncode == 0
