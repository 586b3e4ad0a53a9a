"""The HDF5 scan cache through `lidarseg prepare`: bit-exact content, reuse, rebuilds, bad caches."""

from __future__ import annotations

import json
import os
from pathlib import Path

import h5py
import numpy as np
import pytest

from lidarseg_cli import __version__
from lidarseg_cli.cli.app import main
from lidarseg_cli.config.schema import DatasetConfig
from lidarseg_cli.datasets import cache
from lidarseg_cli.datasets.semantickitti import INFO, dataset
from lidarseg_cli.errors import DataError


def _prepare(capsys: pytest.CaptureFixture[str], root: Path, cache_dir: Path, *extra: str) -> tuple[int, dict, str]:
    code = main(
        [
            "prepare",
            "semantickitti",
            "--root",
            str(root),
            "--split",
            "train",
            "--sequences",
            "00",
            "--cache-dir",
            str(cache_dir),
            "--workers",
            "2",
            "--json",
            *extra,
        ]
    )
    out, err = capsys.readouterr()
    return code, (json.loads(out) if code == 0 else {}), err


def _cfg(root: Path, cache_dir: Path, **kw: object) -> DatasetConfig:
    return DatasetConfig(name="semantickitti", root=str(root), splits={"train": ["00"]}, cache_dir=str(cache_dir), **kw)


def test_cache_bit_exact_and_reused(kitti_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, doc, _ = _prepare(capsys, kitti_root, tmp_path / "c")
    assert code == 0 and doc["schema"] == "lidarseg.prepare/1"
    (split,) = doc["splits"]
    assert split["status"] == "built" and split["scans"] == 3 and split["points"] == 124668 + 124605 + 124478
    path = Path(split["path"])
    assert path.parent.parent == tmp_path / "c" and path.suffix == ".h5"
    # no temp files or shards left; the writer lock file stays (waiters must share its inode)
    assert sorted(p.name for p in path.parent.iterdir()) == [path.name, cache.lock_path(path).name]
    with h5py.File(path, "r") as f:
        assert f.attrs["schema_version"] == cache.SCHEMA_VERSION and f.attrs["dataset"] == "semantickitti"
        assert f.attrs["split"] == "train" and f.attrs["toolbox_version"] == __version__
        assert f.attrs["label_map_hash"] == INFO.label_map_hash()
        assert f.attrs["source_root"] == str(kitti_root.resolve())
        assert f["labels"].dtype == np.uint8 and f["raw_labels"].dtype == np.uint32
        assert f["offsets"][()].tolist() == [0, 124668, 124668 + 124605, 373751]
        assert f["counts"][()].tolist() == [124668, 124605, 124478]
    src = cache.CacheSource(path, INFO, "train")
    for i, stem in enumerate(["000000", "000001", "000002"]):
        bin_path = kitti_root / "sequences/00/velodyne" / f"{stem}.bin"
        raw = np.fromfile(kitti_root / "sequences/00/labels" / f"{stem}.label", dtype=np.uint32)
        item = src[i]
        assert item["points"].tobytes() == bin_path.read_bytes()  # bit for bit
        assert np.array_equal(item["labels"], INFO.raw_to_train[raw & 0xFFFF].astype(np.int64))
        assert np.array_equal(item["instance"], (raw >> 16).astype(np.int64))
        assert item["scan_id"] == f"00/{stem}" and item["path"] == str(bin_path)
    with h5py.File(path, "r") as f:
        assert np.array_equal(
            f["raw_labels"][:124668], np.fromfile(kitti_root / "sequences/00/labels/000000.label", dtype=np.uint32)
        )
    # the loader uses the cache, and raw reading gives identical items
    cached = dataset.open(_cfg(kitti_root, tmp_path / "c"), "train")
    raw_src = dataset.open(_cfg(kitti_root, tmp_path / "c", cache=False), "train")
    assert type(cached).__name__ == "CacheSource" and type(raw_src).__name__ == "RawSource"
    for i in range(3):
        a, b = cached[i], raw_src[i]
        for k in ("points", "labels", "instance"):
            assert a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k])
    mtime = path.stat().st_mtime_ns
    code, doc, _ = _prepare(capsys, kitti_root, tmp_path / "c")
    assert code == 0 and doc["splits"][0]["status"] == "reused" and path.stat().st_mtime_ns == mtime
    code = main(
        [
            "prepare",
            "semantickitti",
            "--root",
            str(kitti_root),
            "--split",
            "train",
            "--sequences",
            "00",
            "--cache-dir",
            str(tmp_path / "c"),
        ]
    )
    assert code == 0 and "reused" in capsys.readouterr().out


def test_env_cache_dir(kitti_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("LIDARSEG_CACHE_DIR", str(tmp_path / "env"))
    assert cache.cache_root() == tmp_path / "env"
    assert cache.cache_root(tmp_path / "x") == tmp_path / "x"
    cfg = DatasetConfig(name="semantickitti", root=str(kitti_root), splits={"train": ["00"]})
    refs = dataset.list_scans(cfg, "train")
    assert cache.cache_path(dataset, cfg, "train", refs).parent == tmp_path / "env" / "semantickitti"


def test_changed_source_rebuilds(kitti_copy: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, doc, _ = _prepare(capsys, kitti_copy, tmp_path / "c")
    assert code == 0
    lab = kitti_copy / "sequences/00/labels/000001.label"
    os.utime(lab)  # touched, same content: reused after the hash check
    code, doc, _ = _prepare(capsys, kitti_copy, tmp_path / "c")
    assert doc["splits"][0]["status"] == "reused" and "content unchanged" in doc["splits"][0]["reason"]
    raw = np.fromfile(lab, dtype=np.uint32)
    raw[:100] = 50  # building
    raw.tofile(lab)
    st = lab.stat()
    os.utime(lab, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    # a stale cache is not used by readers
    cfg = _cfg(kitti_copy, tmp_path / "c")
    assert type(dataset.open(cfg, "train")).__name__ == "RawSource"
    assert "stale" in capsys.readouterr().err
    code, doc, _ = _prepare(capsys, kitti_copy, tmp_path / "c")
    assert code == 0 and doc["splits"][0]["status"] == "rebuilt" and "00/000001 changed" in doc["splits"][0]["reason"]
    src = dataset.open(cfg, "train")
    assert type(src).__name__ == "CacheSource"
    assert (src[1]["labels"][:100] == 12).all()


@pytest.mark.parametrize(("compression", "chunk_rows"), [("lzf", 0), ("gzip1", 0), ("none", 65536)])
def test_layouts_equal(kitti_root: Path, tmp_path: Path, compression: str, chunk_rows: int) -> None:
    a = cache.build_split_cache(dataset, _cfg(kitti_root, tmp_path / "a"), "train")
    b = cache.build_split_cache(
        dataset, _cfg(kitti_root, tmp_path / "b"), "train", compression=compression, chunk_rows=chunk_rows
    )
    sa, sb = cache.CacheSource(Path(a["path"]), INFO, "train"), cache.CacheSource(Path(b["path"]), INFO, "train")
    for i in (2, 0):
        assert all(np.array_equal(sa[i][k], sb[i][k]) for k in ("points", "labels", "instance"))
    with h5py.File(b["path"], "r") as f:
        assert f["points"].compression == {"lzf": "lzf", "gzip1": "gzip", "none": None}[compression]


def test_bad_cache_files(kitti_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, doc, _ = _prepare(capsys, kitti_root, tmp_path / "c")
    path = Path(doc["splits"][0]["path"])
    good = path.read_bytes()
    cfg = _cfg(kitti_root, tmp_path / "c")
    # corrupt file
    path.write_bytes(good[:4096])
    with pytest.raises(DataError, match="is corrupt or not an HDF5 file"):
        dataset.open(cfg, "train")
    code, _, err = _prepare(capsys, kitti_root, tmp_path / "c")
    assert code == 4 and "corrupt" in err and str(path) in err and len(err.strip().splitlines()) == 1
    # foreign HDF5 file
    path.unlink()
    with h5py.File(path, "w") as f:
        f["x"] = np.arange(3)
    with pytest.raises(DataError, match="not a lidarseg scan cache"):
        cache.CacheSource(path, INFO, "train")
    code, _, err = _prepare(capsys, kitti_root, tmp_path / "c")
    assert code == 4 and "foreign" in err
    code, doc, _ = _prepare(capsys, kitti_root, tmp_path / "c", "--rebuild")
    assert code == 0 and doc["splits"][0]["status"] == "built"
    # older schema: readers refuse it, prepare rebuilds it
    with h5py.File(path, "a") as f:
        f.attrs["schema_version"] = 0
    with pytest.raises(DataError, match="schema version 0"):
        dataset.open(cfg, "train")
    code, doc, _ = _prepare(capsys, kitti_root, tmp_path / "c")
    assert code == 0 and doc["splits"][0]["status"] == "rebuilt"
    with h5py.File(path, "r") as f:
        assert f.attrs["schema_version"] == cache.SCHEMA_VERSION


def test_failed_run_keeps_valid_cache(kitti_copy: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, doc, _ = _prepare(capsys, kitti_copy, tmp_path / "c")
    path = Path(doc["splits"][0]["path"])
    before = path.read_bytes()
    bad = kitti_copy / "sequences/00/velodyne/000002.bin"
    bad.write_bytes(bad.read_bytes()[:-6])
    code, _, err = _prepare(capsys, kitti_copy, tmp_path / "c")
    assert code == 4 and "not a multiple of 16" in err and str(bad) in err
    assert path.read_bytes() == before
    assert not [p for p in path.parent.iterdir() if p.name.endswith(".h5") and p != path]


@pytest.mark.parametrize(
    ("case", "match"),
    [
        ("bin16", "not a multiple of 16"),
        ("count", "labels but scan"),
        ("nan", "NaN or infinite"),
        ("empty", "is empty"),
        ("no_sequences", "has no sequences/ directory"),
        ("sequence_dir", "single sequence directory"),
        ("wrong_root", "does not exist"),
        ("velodyne", "has no velodyne/ folder"),
    ],
)
def test_cli_bad_input(
    kitti_copy: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], case: str, match: str
) -> None:
    root = kitti_copy
    seq = kitti_copy / "sequences" / "00"
    b = seq / "velodyne" / "000001.bin"
    if case == "bin16":
        b.write_bytes(b.read_bytes() + b"\x00" * 4)
    elif case == "count":
        lab = seq / "labels" / "000001.label"
        lab.write_bytes(lab.read_bytes()[:-8])
    elif case == "nan":
        pts = np.fromfile(b, dtype=np.float32).reshape(-1, 4)
        pts[10, 1] = np.nan
        pts.tofile(b)
    elif case == "empty":
        b.write_bytes(b"")
    elif case == "no_sequences":
        (kitti_copy / "sequences").rename(kitti_copy / "seqs")
    elif case == "sequence_dir":
        root = seq
    elif case == "wrong_root":
        root = tmp_path / "missing"
    elif case == "velodyne":
        (seq / "velodyne").rename(seq / "velodyne_points")
    code, _, err = _prepare(capsys, root, tmp_path / "c")
    assert code == 4
    lines = err.strip().splitlines()
    assert lines[-1].startswith("lidarseg: error: ") and match in lines[-1] and "Traceback" not in err
    assert "(" in lines[-1]  # carries the fix
    assert not list((tmp_path / "c").rglob("*.h5"))


def test_cli_usage_errors(kitti_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["prepare", "semantickitti", "--root", str(kitti_root), "--sequences", "00"])
    assert code == 2 and "--sequences" in capsys.readouterr().err
    code = main(
        [
            "prepare",
            "semantickitti",
            "--root",
            str(kitti_root),
            "--split",
            "train",
            "--sequences",
            "00",
            "--cache-dir",
            str(tmp_path),
            "--compression",
            "zstd",
        ]
    )
    assert code == 2 and "unknown compression" in capsys.readouterr().err
