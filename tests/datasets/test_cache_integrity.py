"""Cache integrity: one writer per cache file (concurrent and killed `prepare` runs), and damage caught on read.

Damage is 4 KiB overwritten inside a valid cache file (same size), at byte offsets found with h5py's
``id.get_offset()``: inside the points, the labels, the raw labels and the index. ``train``, ``eval``
and ``prepare --verify`` must stop with exit 4 and one line naming the file and the scan.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from filelock import FileLock, Timeout
from helpers import SEMANTICKITTI_ROOT, require_test_data

from lidarseg_cli.cli.app import main
from lidarseg_cli.config.schema import DatasetConfig
from lidarseg_cli.datasets import cache
from lidarseg_cli.datasets.semantickitti import INFO, dataset
from lidarseg_cli.errors import DataError

ROUNDS = int(os.environ.get("LIDARSEG_TEST_CONCURRENT_ROUNDS", "3"))
"""Rounds of two concurrent `prepare` runs (the issue's check is 20: set this variable to run it)."""

SCANS = ("00/000000", "00/000001", "00/000002")


def _cfg(root: Path, cache_dir: Path, split: str = "train") -> DatasetConfig:
    return DatasetConfig(name="semantickitti", root=str(root), splits={split: ["00"]}, cache_dir=str(cache_dir))


def _prepare_args(root: Path, cache_dir: Path, *extra: str, split: str = "train") -> list[str]:
    return [
        "prepare", "semantickitti", "--root", str(root), "--split", split, "--sequences", "00",
        "--cache-dir", str(cache_dir), "--json", *extra,
    ]  # fmt: skip


def _cli(*args: str, env: dict[str, str] | None = None, **kw: object) -> subprocess.Popen[str]:
    """Start ``python -m lidarseg_cli ARGS`` (stdout and stderr piped, text)."""
    return subprocess.Popen(
        [sys.executable, "-m", "lidarseg_cli", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, **(env or {})},
        **kw,  # type: ignore[arg-type]
    )


def _last_error(err: str) -> str:
    lines = err.strip().splitlines()
    assert lines and "Traceback" not in err, err
    assert lines[-1].startswith("lidarseg: error: "), err
    return lines[-1]


@pytest.fixture
def kitti30(tmp_path: Path) -> Path:
    """A 30-scan sequence 00: the 3 real scans copied 10 times (as the issue's reproduction had)."""
    src = require_test_data(SEMANTICKITTI_ROOT / "sequences" / "00")
    root = tmp_path / "kitti30"
    vel, lab = root / "sequences/00/velodyne", root / "sequences/00/labels"
    vel.mkdir(parents=True)
    lab.mkdir(parents=True)
    stems = sorted(p.stem for p in (src / "velodyne").glob("*.bin"))
    for n in range(30):
        stem = stems[n % len(stems)]
        shutil.copyfile(src / "velodyne" / f"{stem}.bin", vel / f"{n:06d}.bin")
        shutil.copyfile(src / "labels" / f"{stem}.label", lab / f"{n:06d}.label")
    return root


def _assert_same_cache(a: Path, b: Path) -> None:
    """Two cache files hold the same datasets and attributes (but the build time and the digest over it)."""
    with h5py.File(a, "r") as fa, h5py.File(b, "r") as fb:
        assert sorted(fa) == sorted(fb)
        for key in fa:
            assert fa[key].dtype == fb[key].dtype and np.array_equal(fa[key][()], fb[key][()]), key
        skip = {"created", "index_digest"}
        assert {k: v for k, v in fa.attrs.items() if k not in skip} == {
            k: v for k, v in fb.attrs.items() if k not in skip
        }


# ------------------------------------------------------------------------------------------------
# one writer per cache file


def test_concurrent_prepares_both_succeed(kitti30: Path, tmp_path: Path) -> None:
    clean = cache.build_split_cache(dataset, _cfg(kitti30, tmp_path / "clean"), "train")
    for r in range(ROUNDS):
        cache_dir = tmp_path / f"shared-{r}"
        procs = [_cli(*_prepare_args(kitti30, cache_dir, "--workers", "2")) for _ in range(2)]
        outs = [p.communicate(timeout=300) for p in procs]
        for p, (_, err) in zip(procs, outs, strict=True):
            assert p.returncode == 0, f"round {r}: {err}"
        docs = [json.loads(out)["splits"][0] for out, _ in outs]
        assert sorted(d["status"] for d in docs) == ["built", "reused"], docs  # one writer, the other reuses
        path = Path(docs[0]["path"])
        assert docs[1]["path"] == str(path)
        _assert_same_cache(path, Path(clean["path"]))
        leftovers = sorted(p.name for p in path.parent.iterdir())
        assert leftovers == [path.name, cache.lock_path(path).name], leftovers


def _wait_for_shards(cache_dir: Path, n: int, proc: subprocess.Popen[str]) -> None:
    deadline = time.monotonic() + 120
    while len(list(cache_dir.glob("semantickitti/*.parts/*.npz"))) < n:
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "the first prepare wrote no shards"
        time.sleep(0.05)


def test_second_prepare_waits_and_reuses(kitti30: Path, tmp_path: Path) -> None:
    cache_dir = tmp_path / "c"
    first = _cli(*_prepare_args(kitti30, cache_dir, "--workers", "1"), env={"LIDARSEG_TEST_SCAN_DELAY": "0.05"})
    try:
        _wait_for_shards(cache_dir, 2, first)  # the first one holds the lock and is building
        second = _cli(*_prepare_args(kitti30, cache_dir, "--workers", "1"))
        out2, err2 = second.communicate(timeout=300)
        out1, err1 = first.communicate(timeout=300)
    finally:
        first.kill()
    assert first.returncode == 0, err1
    assert second.returncode == 0, err2
    assert "waiting for another process" in err2 and "waiting" not in err1
    waits = [line for line in err2.splitlines() if "waiting" in line]
    assert len(waits) == 1 and waits[0].startswith("lidarseg: waiting for another process that is writing ")
    a, b = json.loads(out1)["splits"][0], json.loads(out2)["splits"][0]
    assert a["status"] == "built" and b["status"] == "reused" and "another process" in b["reason"]


def _children(pid: int) -> list[int]:
    """The child processes of ``pid`` (Linux /proc; elsewhere none are checked)."""
    listing = Path(f"/proc/{pid}/task/{pid}/children")
    return [int(c) for c in listing.read_text().split()] if listing.exists() else []


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return False
    return state not in ("Z", "X")  # a zombie has exited


@pytest.mark.skipif(sys.platform == "win32", reason="SIGKILL")
def test_killed_lock_holder_never_blocks(kitti30: Path, tmp_path: Path) -> None:
    cache_dir = tmp_path / "c"
    holder = subprocess.Popen(  # no pipes: reader processes that outlived it would keep them open
        [sys.executable, "-m", "lidarseg_cli", *_prepare_args(kitti30, cache_dir, "--workers", "2")],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env={**os.environ, "LIDARSEG_TEST_SCAN_DELAY": "0.2"},
    )
    workers: list[int] = []
    try:
        _wait_for_shards(cache_dir, 3, holder)
        (lock,) = cache_dir.glob("semantickitti/*.h5.lock")
        with pytest.raises(Timeout):  # it really holds the lock
            FileLock(lock).acquire(blocking=False)
        workers = _children(holder.pid)
        holder.send_signal(signal.SIGKILL)  # only the parent: its reader processes must notice and exit
        holder.wait(30)
        deadline = time.monotonic() + 30
        while any(_alive(pid) for pid in workers):
            assert time.monotonic() < deadline, f"reader processes {workers} outlived the killed prepare"
            time.sleep(0.1)
    finally:
        holder.kill()
        holder.wait(30)
        for pid in filter(_alive, workers):
            os.kill(pid, signal.SIGKILL)
    assert holder.returncode == -signal.SIGKILL
    assert lock.exists()  # the lock file stays behind, its OS lock went with the process
    stray = lock.with_name(f".{lock.name.removesuffix('.lock')}.tmp99999")
    stray.write_bytes(b"half a cache of a killed writer")
    after = _cli(*_prepare_args(kitti30, cache_dir, "--workers", "1"))
    out, err = after.communicate(timeout=300)
    assert after.returncode == 0, err
    assert "waiting" not in err
    doc = json.loads(out)["splits"][0]
    assert doc["status"] == "built" and doc["resumed_scans"] >= 3 and doc["scans"] == 30
    assert not stray.exists()
    assert cache.verify_cache(Path(doc["path"]), INFO, "train") == []


# ------------------------------------------------------------------------------------------------
# damage caught on read


INDEX_DAMAGE = r"the index of cache file .* is damaged|is corrupt or not an HDF5 file"
"""What damage to the index says: its digest fails, or h5py cannot open the file (4 KiB of a small index also
hit the HDF5 headers between its datasets)."""


def _region(path: Path, what: str) -> tuple[int, int, str]:
    """(byte offset in the file, bytes to overwrite there, the pattern the error line must match)."""
    with h5py.File(path, "r") as f:
        offsets = f["offsets"][()]
        starts = {k: f[k].id.get_offset() for k in ("points", "labels", "raw_labels", "offsets", "checksums")}
    if what == "points":  # the middle of scan 1's points
        at = starts["points"] + int(offsets[1] + (offsets[2] - offsets[1]) // 2) * 16
        return at, 4096, f"scan {SCANS[1]} fails its checksum"
    if what == "labels":  # inside scan 2's train labels (1 byte per point)
        return starts["labels"] + int(offsets[2]) + 50_000, 4096, f"scan {SCANS[2]} fails its checksum"
    if what == "raw_labels":  # the first 4 KiB of scan 0's raw labels
        return starts["raw_labels"], 4096, f"scan {SCANS[0]} fails its checksum"
    if what == "index":  # 4 KiB from the per-scan checksums on: the index datasets and the headers among them
        return starts["checksums"], 4096, INDEX_DAMAGE
    assert what == "offsets"  # only the 32 bytes of /offsets: the HDF5 structure stays readable
    return starts["offsets"], 4 * 8, r"the index of cache file .* is damaged"


def _damage(path: Path, what: str) -> str:
    """Overwrite a region of ``path`` with other bytes, keeping its size; returns the pattern the error must match."""
    offset, n, expect = _region(path, what)
    size = path.stat().st_size
    with path.open("r+b") as fh:
        fh.seek(offset)
        old = fh.read(n)
        new = np.random.default_rng(len(what)).integers(0, 256, len(old), dtype=np.uint8).tobytes()
        assert new != old and len(old) == n
        fh.seek(offset)
        fh.write(new)
    assert path.stat().st_size == size
    return expect


def _swap_blocks(path: Path) -> None:
    """Swap two 4 KiB blocks inside scan 1's points: every byte value stays, only their place changes."""
    offset, _, _ = _region(path, "points")
    with path.open("r+b") as fh:
        fh.seek(offset)
        a, b = fh.read(4096), fh.read(4096)
        assert a != b
        fh.seek(offset)
        fh.write(b + a)


def _built(tmp_path: Path, split: str = "train") -> Path:
    kitti = require_test_data(SEMANTICKITTI_ROOT)
    return Path(cache.build_split_cache(dataset, _cfg(kitti, tmp_path / "c", split), split, workers=1)["path"])


def test_intact_cache_verifies(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = _built(tmp_path)
    with h5py.File(path, "r") as f:
        assert f.attrs["schema_version"] == cache.SCHEMA_VERSION == 2
        assert f["checksums"].shape == (3, 3, 2) and f["checksums"].dtype == np.uint64
    assert cache.verify_cache(path, INFO, "train") == []
    assert main(_prepare_args(SEMANTICKITTI_ROOT, tmp_path / "c", "--workers", "1", "--verify")) == 0
    doc = json.loads(capsys.readouterr().out)["splits"][0]
    assert doc["status"] == "reused" and doc["verify"] == {"checked_scans": 3, "damaged": [], "rebuilt": False}


@pytest.mark.parametrize("what", ["points", "labels", "raw_labels", "index", "offsets", "swapped"])
def test_damage_is_caught_and_rebuilt(what: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = _built(tmp_path)
    intact = path.read_bytes()
    if what == "swapped":
        _swap_blocks(path)
        expect = f"scan {SCANS[1]} fails its checksum"
    else:
        expect = _damage(path, what)
    scan = next((s for s in SCANS if s in expect), None)
    # the reader
    if scan is None:
        with pytest.raises(DataError, match=expect):
            cache.CacheSource(path, INFO, "train")
    else:
        src = cache.CacheSource(path, INFO, "train")
        with pytest.raises(DataError, match=expect) as exc:
            src[SCANS.index(scan)]
        assert str(path) in exc.value.one_line() and "--rebuild" in exc.value.one_line()
        for i, other in enumerate(SCANS):  # the other scans are intact and still readable
            if other != scan:
                assert src[i]["scan_id"] == other
    # prepare --verify: exit 4, one line naming the file and the scan
    assert main(_prepare_args(SEMANTICKITTI_ROOT, tmp_path / "c", "--workers", "1", "--verify")) == 4
    line = _last_error(capsys.readouterr().err)
    assert str(path) in line and re.search(expect if scan is None else scan, line) and "--rebuild" in line, line
    assert path.read_bytes() != intact  # it reports, it does not touch the file
    # prepare --verify --rebuild: reports the damage, rebuilds, and the new cache is whole
    assert main(_prepare_args(SEMANTICKITTI_ROOT, tmp_path / "c", "--workers", "1", "--verify", "--rebuild")) == 0
    doc = json.loads(capsys.readouterr().out)["splits"][0]
    damaged = doc["verify"]["damaged"]
    assert doc["verify"]["rebuilt"] and (
        damaged == [f"{scan} ({what})"] if what in ("points", "labels", "raw_labels") else len(damaged) == 1
    )
    assert cache.verify_cache(path, INFO, "train") == []
    _assert_same_cache(path, _built(tmp_path / "fresh"))


# ------------------------------------------------------------------------------------------------
# train and eval on a damaged cache


def _run_sets(cache_dir: Path, iterations: int = 1) -> list[str]:
    sets = [
        f'dataset.root="{SEMANTICKITTI_ROOT}"',
        'dataset.splits={train = ["00"], val = ["00"]}',
        "dataset.voxel_size=2.0",  # few voxels: a fast step on CPU
        "dataset.cache=true",
        f'dataset.cache_dir="{cache_dir}"',
        f"train.iterations={iterations}",
        "train.batch_size=3",  # one step reads all three scans
        f"train.val_interval={iterations}",
        f"train.checkpoint_interval={iterations}",
        "train.seed=1",
    ]
    return [arg for s in sets for arg in ("--set", s)]


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A one-step checkpoint trained through an intact cache (its config reads the cache)."""
    tmp = tmp_path_factory.mktemp("ckpt")
    work = tmp / "work"
    sets = [*_run_sets(tmp / "cache"), "--set", "train.batch_size=1"]
    args = ["train", "-p", "minkunet-18-w16", *sets, "-w", str(work), "--device", "cpu"]
    assert main(args) == 0
    return work / "last.pt"


@pytest.mark.parametrize("what", ["points", "labels", "index"])
def test_train_and_eval_stop_on_damage(
    what: str, checkpoint: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cache_dir = tmp_path / "cache"
    for split in ("train", "val"):
        assert main(_prepare_args(SEMANTICKITTI_ROOT, cache_dir, "--workers", "1", split=split)) == 0
    capsys.readouterr()
    work = tmp_path / "w"
    for split, args in (
        ("train", ["train", "-p", "minkunet-18-w16", *_run_sets(cache_dir), "-w", str(work), "--device", "cpu"]),
        ("val", ["eval", "-c", str(checkpoint), "--set", f'dataset.cache_dir="{cache_dir}"', "--device", "cpu"]),
    ):
        (path,) = cache_dir.glob(f"semantickitti/{split}-*.h5")
        expect = _damage(path, what)
        assert main(args) == 4, split
        line = _last_error(capsys.readouterr().err)
        assert str(path) in line and re.search(expect, line) and "--rebuild" in line, line
