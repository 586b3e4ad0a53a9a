"""Interruption hardening: SIGKILL at a random step + resume, torn checkpoints and HDF5 caches."""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from lidarseg_cli.datasets import cache
from lidarseg_cli.engine import checkpoint as ckpt
from lidarseg_cli.errors import DataError

ENGINE_TESTS = Path(__file__).resolve().parents[1] / "engine"
sys.path.insert(0, str(ENGINE_TESTS))
from tinyrun import tiny_trainer  # noqa: E402

SEED = int(os.environ.get("LIDARSEG_TEST_SEED", random.SystemRandom().randrange(1 << 30)))

_KILL = """
import os, signal, sys
sys.path.insert(0, {tests!r})
from pathlib import Path
from tinyrun import tiny_trainer

def hook(trainer, event):
    if event == "step" and trainer.state.step == {kill_at}:
        os.kill(os.getpid(), signal.SIGKILL)

tiny_trainer(Path({work!r}), hooks=[hook], checkpoint_interval=3).run()
"""


def test_sigkill_at_a_random_step_then_resume_gives_the_uninterrupted_weights(tmp_path: Path) -> None:
    kill_at = random.Random(SEED).randint(1, 11)  # any step, checkpoint or not
    note = f"kill at step {kill_at} (LIDARSEG_TEST_SEED={SEED})"
    reference = tiny_trainer(tmp_path / "ref", checkpoint_interval=3)
    reference.run()
    work = tmp_path / "killed"
    script = textwrap.dedent(_KILL.format(tests=str(ENGINE_TESTS), kill_at=kill_at, work=str(work)))
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    saved = ckpt.load_checkpoint(work / "last.pt")["state"]["step"] if (work / "last.pt").exists() else 0
    # checkpoints: every 3 steps and at each validation (every 4); the kill comes before step kill_at's own
    assert saved == max([s for s in (3, 4, 6, 8, 9) if s < kill_at], default=0), note
    resumed = tiny_trainer(work, resume=saved > 0, checkpoint_interval=3)
    assert resumed.run()["steps"] == 12
    for (k, v), (_, w) in zip(reference.model.state_dict().items(), resumed.model.state_dict().items(), strict=True):
        assert torch.equal(v, w), f"{k}: {note}"
    assert resumed.scheduler.last_epoch == reference.scheduler.last_epoch


@pytest.mark.parametrize("fraction", [0.0, 0.1, 0.5, 0.9, 0.999])
def test_truncated_checkpoint_is_never_valid(tmp_path: Path, fraction: float) -> None:
    path = tmp_path / "last.pt"
    ckpt.save_checkpoint({"model": {"w": torch.arange(1000.0)}}, path)
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * fraction)])
    with pytest.raises(DataError):
        ckpt.load_checkpoint(path)


@pytest.fixture(scope="module")
def cache_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from lidarseg_cli.datasets.semantickitti import INFO

    path = tmp_path_factory.mktemp("cache") / "train-x.h5"
    parts = path.with_name("parts")
    parts.mkdir()
    metas = []
    rng = np.random.default_rng(0)
    for i in range(3):
        pts = rng.normal(size=(5000, 4)).astype(np.float32)
        raw = rng.integers(0, 60, 5000).astype(np.uint32)
        np.savez(parts / f"00_{i:06d}.npz", points=pts, raw=raw, labels=INFO.map_labels(raw))
        metas.append({"scan_id": f"00/{i:06d}", "path": f"{i}.bin", "count": 5000, "digest": "0" * 32,
                      "stat": [0, 0, 0, 0], "labelled": True})  # fmt: skip
    cache.write_cache(path, metas, parts, {"label_map_hash": INFO.label_map_hash()})
    return path


@pytest.mark.parametrize("fraction", [0.0, 0.05, 0.3, 0.6, 0.95, 0.9999])
def test_truncated_hdf5_cache_is_never_read_as_valid(cache_file: Path, tmp_path: Path, fraction: float) -> None:
    from lidarseg_cli.datasets.semantickitti import INFO

    good = cache.CacheSource(cache_file, INFO, "train")
    assert len(good) == 3 and good[2]["points"].shape == (5000, 4)
    torn = tmp_path / cache_file.name
    data = cache_file.read_bytes()
    torn.write_bytes(data[: int(len(data) * fraction)])
    with pytest.raises(DataError, match="corrupt or not an HDF5 file"):
        cache.CacheSource(torn, INFO, "train")


def test_cache_build_writes_only_through_a_temporary_file(cache_file: Path) -> None:
    assert not [p for p in cache_file.parent.iterdir() if ".tmp" in p.name]
    with h5py.File(cache_file, "r") as f:
        assert f.attrs["format"] == cache.FORMAT and int(f.attrs["points"]) == 15000
