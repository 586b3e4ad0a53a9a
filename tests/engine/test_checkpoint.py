"""Checkpoint atomicity, integrity checks and the weights-only refusal of pickled code."""

from __future__ import annotations

import io
import os
import pickle
import random
import struct
from pathlib import Path

import numpy as np
import pytest
import torch

from lidarseg_cli.engine import checkpoint as ckpt
from lidarseg_cli.errors import DataError


def _payload() -> dict:
    return {
        "model": {
            "family": "tiny",
            "variant": "mlp",
            "num_classes": 4,
            "class_names": ["a", "b", "c", "d"],
            "state_dict": {"w": torch.arange(6.0).reshape(2, 3)},
        },
        "state": {"step": 7, "rng": ckpt.rng_state()},
    }


def test_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "last.pt"
    digest = ckpt.save_checkpoint(_payload(), path)
    assert digest == ckpt.file_sha256(path)
    data = ckpt.load_checkpoint(path)
    assert data["format"] == ckpt.FORMAT
    assert torch.equal(data["model"]["state_dict"]["w"], torch.arange(6.0).reshape(2, 3))
    assert data["state"]["step"] == 7
    assert not [p for p in tmp_path.iterdir() if p.name != "last.pt"]  # no temp file left behind


def test_rng_state_round_trip() -> None:
    state = ckpt.rng_state()
    expected = (torch.rand(3), np.random.rand(3), random.random())
    torch.rand(5), np.random.rand(5), random.random()
    ckpt.set_rng_state(state)
    assert torch.equal(torch.rand(3), expected[0])
    assert np.array_equal(np.random.rand(3), expected[1])
    assert random.random() == expected[2]


def test_truncated_and_corrupt_files_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "c.pt"
    ckpt.save_checkpoint(_payload(), path)
    data = path.read_bytes()
    for cut in (len(data) - 1, len(data) - 48, len(data) // 2, 10):
        torn = tmp_path / f"torn{cut}.pt"
        torn.write_bytes(data[:cut])
        with pytest.raises(DataError, match=r"truncated|not a lidarseg checkpoint"):
            ckpt.load_checkpoint(torn)
    flipped = bytearray(data)
    flipped[100] ^= 0xFF
    (tmp_path / "flip.pt").write_bytes(bytes(flipped))
    with pytest.raises(DataError, match="checksum"):
        ckpt.load_checkpoint(tmp_path / "flip.pt")


def test_missing_directory_and_foreign_files(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="does not exist"):
        ckpt.load_checkpoint(tmp_path / "nope.pt")
    with pytest.raises(DataError, match="directory"):
        ckpt.load_checkpoint(tmp_path)
    (tmp_path / "text.pt").write_text("hello, not a checkpoint at all, long enough to pass the size test" * 2)
    with pytest.raises(DataError, match="not a lidarseg checkpoint"):
        ckpt.load_checkpoint(tmp_path / "text.pt")
    torch.save({"w": torch.zeros(2)}, tmp_path / "plain.pt")  # a plain torch file without trailer
    with pytest.raises(DataError, match="not a lidarseg checkpoint"):
        ckpt.load_checkpoint(tmp_path / "plain.pt")


class _RunsCode:
    def __reduce__(self) -> tuple:
        return (os.system, ("touch pwned",))


def test_pickled_code_is_refused_even_with_a_valid_trailer(tmp_path: Path) -> None:
    buffer = io.BytesIO()
    torch.save({"format": ckpt.FORMAT, "evil": _RunsCode()}, buffer)
    data = buffer.getvalue()
    import hashlib

    trailer = struct.pack("<8sQ32s", ckpt.MAGIC, len(data), hashlib.sha256(data).digest())
    path = tmp_path / "evil.pt"
    path.write_bytes(data + trailer)
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        with pytest.raises(DataError, match="refusing"):
            ckpt.load_checkpoint(path)
        with pytest.raises(DataError, match="refusing"):
            ckpt.load_torch_file_safely(_plain_evil(tmp_path))
    finally:
        os.chdir(cwd)
    assert not (tmp_path / "pwned").exists()
    assert pickle.dumps(_RunsCode())  # the object really would run code when unpickled unsafely


def _plain_evil(tmp_path: Path) -> Path:
    path = tmp_path / "plain_evil.pt"
    torch.save({"evil": _RunsCode()}, path)
    return path


def test_model_mismatch_is_a_data_error(tmp_path: Path) -> None:
    path = tmp_path / "c.pt"
    ckpt.save_checkpoint(_payload(), path)
    data = ckpt.load(path)
    ckpt.check_compatible(data, path, family="tiny", variant="mlp", num_classes=4)
    with pytest.raises(DataError, match="tiny/mlp model"):
        ckpt.check_compatible(data, path, family="minkunet", variant="18-w16", num_classes=4)
    with pytest.raises(DataError, match="4 classes"):
        ckpt.check_compatible(data, path, family="tiny", variant="mlp", num_classes=19)
    with pytest.raises(DataError, match="does not fit"):
        ckpt.load_state_dict_checked(torch.nn.Linear(3, 3), data.model.state_dict, path)


def _disk_full(*args: object, **kwargs: object) -> None:
    """Stands in for an ``os`` call of the checkpoint writer that fails."""
    raise OSError("disk full")


def test_a_failed_write_keeps_the_old_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "last.pt"
    ckpt.save_checkpoint(_payload(), path)
    before = path.read_bytes()

    monkeypatch.setattr(ckpt.os, "fsync", _disk_full)
    with pytest.raises(OSError, match="disk full"):
        ckpt.save_checkpoint({"other": 1}, path)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["last.pt"]


def test_the_record_round_trips_with_the_old_keys_on_disk(tmp_path: Path) -> None:
    path = tmp_path / "r.pt"
    ckpt.save_checkpoint(_payload(), path)  # the layout the trainer has always written
    record = ckpt.load(path)
    assert (record.model.family, record.state.step, record.teacher) == ("tiny", 7, None)
    assert record.state.rng is not None and record.config is None
    ckpt.save(record, tmp_path / "again.pt")
    data = ckpt.load_checkpoint(tmp_path / "again.pt")
    assert data["state"]["step"] == 7 and torch.equal(data["model"]["state_dict"]["w"], torch.arange(6.0).reshape(2, 3))
    assert set(data) >= {"format", "model", "state", "config", "dataset", "backend", "weight_layout"}


def test_configs_stored_before_the_aligned_grid_keep_the_scans_lowest_point() -> None:
    """A checkpoint without ``dataset.grid_align`` was trained on grids starting at each scan's lowest voxel."""
    from lidarseg_cli.backends.grid import GRID_ALIGN
    from lidarseg_cli.config.schema import RunConfig
    from lidarseg_cli.engine.checkpoint import upgrade_config

    old = {"model": {"family": "minkunet"}, "dataset": {"name": "semantickitti", "voxel_size": 0.05}}
    assert RunConfig.model_validate(upgrade_config(old)).dataset.grid_align == 1
    new = RunConfig().model_dump(mode="json")
    assert new["dataset"]["grid_align"] == GRID_ALIGN == 64
    assert upgrade_config(new) == new


@pytest.mark.parametrize("links", [True, False])
def test_a_duplicated_checkpoint_survives_the_next_write_of_its_source(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, links: bool
) -> None:
    """best.pt from last.pt without a second serialisation: a hard link (or a copy), never a shared future."""

    def no_links(*args: object) -> None:
        raise OSError("hard links are not supported here")

    if not links:
        monkeypatch.setattr(ckpt.os, "link", no_links)
    last, best = tmp_path / "last.pt", tmp_path / "best.pt"
    ckpt.save_checkpoint({"other": 0}, best)  # an older best is replaced, atomically
    ckpt.save_checkpoint(_payload(), last)
    ckpt.duplicate_checkpoint(last, best)
    assert best.read_bytes() == last.read_bytes()
    assert (os.stat(best).st_ino == os.stat(last).st_ino) is links
    ckpt.save_checkpoint({"other": 2}, last)  # the next write of last.pt leaves best.pt as it was
    assert ckpt.load_checkpoint(best)["state"]["step"] == 7 and ckpt.load_checkpoint(last)["other"] == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["best.pt", "last.pt"]  # no temp file left behind


def test_a_failed_duplicate_keeps_the_old_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    last, best = tmp_path / "last.pt", tmp_path / "best.pt"
    ckpt.save_checkpoint({"other": 0}, best)
    ckpt.save_checkpoint(_payload(), last)
    before = best.read_bytes()

    monkeypatch.setattr(ckpt.os, "replace", _disk_full)
    with pytest.raises(OSError, match="disk full"):
        ckpt.duplicate_checkpoint(last, best)
    assert best.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["best.pt", "last.pt"]
