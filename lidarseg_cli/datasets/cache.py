"""The HDF5 scan cache: build (parallel, resumable, atomic, one writer at a time), validate, and read by scan.

One file per data set and split, ``<cache dir>/<dataset>/<split>-<key>.h5`` (``key`` = digest of the
source root, sequences and label folder). Layout (``docs/datasets.md``): all scans concatenated in
``/points`` float32 [P, 4], ``/labels`` uint8 [P] (train ids) and ``/raw_labels`` uint32 [P], indexed
by ``/offsets`` int64 [S + 1]; per-scan ``/scan_ids``, ``/paths``, ``/counts``, ``/digests``,
``/stat`` (size and mtime of the sources, for the fast freshness check) and ``/checksums``.

Building: worker processes read, validate, map and hash scans and each writes a per-scan shard
(``<cache>.parts/<scan>.npz``, atomically); the parent alone writes the HDF5 file, into a temporary
file in the same directory that is ``os.replace``-d into place when complete. An interrupted build
leaves only shards (never a half cache where readers look); a rerun reuses every shard whose sources
are unchanged. A build holds ``<cache>.lock`` (an OS file lock through ``filelock``, released by the
kernel when its holder dies), so concurrent ``prepare`` runs wait for each other and reuse the result;
readers take no lock.

Integrity: every scan's points, labels and raw labels carry a checksum (:func:`_checksum`) that
:class:`CacheSource` verifies on every read, and the index (scan list, offsets, per-scan metadata,
attributes) carries a digest verified on open; damage is a :class:`DataError` naming the file and the
scan. numpy/h5py/filelock only.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import io
import json
import multiprocessing
import os
import shutil
import sys
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from filelock import FileLock, Timeout

from lidarseg_cli import __version__
from lidarseg_cli.datasets.base import CachedDataset, DatasetInfo, Scan, ScanRef, make_item
from lidarseg_cli.errors import DataError, LidarsegError
from lidarseg_cli.io.atomic import replacing

SCHEMA_VERSION = 2
"""Version of the cache layout; a file with another version is rebuilt by ``prepare``.

2: per-scan ``/checksums`` and the ``index_digest`` attribute (1 had no integrity checks)."""

FORMAT = "lidarseg.scan-cache"
DEFAULT_COMPRESSION = "none"
"""Chosen by measurement (docs/datasets.md, "Measured"): float xyz barely compresses, reads dominate."""

_DELAY_ENV = "LIDARSEG_TEST_SCAN_DELAY"  # test-only: seconds to sleep per scan, to interrupt a build
_BLOCK_WORDS = 512  # the checksum's second sum weights 4 KiB blocks (512 little-endian 64-bit words)
_INDEX = ("offsets", "counts", "scan_ids", "paths", "digests", "stat", "checksums")
"""The datasets the index digest covers (with every attribute but the digest itself)."""
REBUILD_HINT = (
    "rebuild it: rerun `lidarseg prepare` for this data set with --rebuild (add --verify to list every damaged scan)"
)


def cache_root(cache_dir: str | os.PathLike[str] | None = None) -> Path:
    """Cache directory: explicit argument > ``LIDARSEG_CACHE_DIR`` > platformdirs user cache dir."""
    if cache_dir:
        return Path(cache_dir).expanduser()
    env = os.environ.get("LIDARSEG_CACHE_DIR")
    if env:
        return Path(env).expanduser()
    import platformdirs

    return Path(platformdirs.user_cache_dir("lidarseg"))


def cache_path(spec: CachedDataset, cfg: Any, split: str, refs: list[ScanRef]) -> Path:
    """Where the cache of one split lives; the key separates roots, sequence selections and cache tags."""
    root = spec.resolve_root(cfg).resolve()
    seqs = sorted({r.scan_id.split("/")[0] for r in refs})
    tag = spec.cache_tag(cfg, split)
    key = hashlib.blake2b(f"{root}|{','.join(seqs)}|{tag}".encode(), digest_size=5).hexdigest()
    return cache_root(cfg.cache_dir) / spec.name / f"{split}-{key}.h5"


def _stat(ref: ScanRef) -> list[int]:
    p = ref.points.stat()
    if ref.label is None:
        return [p.st_size, p.st_mtime_ns, -1, -1]
    try:
        lab = ref.label.stat()
    except FileNotFoundError:
        return [p.st_size, p.st_mtime_ns, -2, -2]
    return [p.st_size, p.st_mtime_ns, lab.st_size, lab.st_mtime_ns]


# ------------------------------------------------------------------------------------------------
# validation of existing files


@functools.lru_cache(maxsize=256)
def _blocks(n_blocks: int) -> tuple[np.ndarray, np.ndarray]:
    """(first word of each 4 KiB block, weights 1..n) of an array of ``n_blocks`` blocks (cached: scans repeat)."""
    return np.arange(0, n_blocks * _BLOCK_WORDS, _BLOCK_WORDS), np.arange(1, n_blocks + 1, dtype=np.uint64)


def _checksum(a: np.ndarray) -> list[int]:
    """[sum, weighted sum] of an array's bytes: its 4 KiB block sums and their position-weighted sum (mod 2^64).

    Fletcher's two-sum construction with 4 KiB blocks as its unit, over little-endian 64-bit words:
    one change anywhere changes the first sum, and blocks moved, swapped or overwritten with other data
    change at least one of them (a false match is about 2^-64 for random damage). It is one memory-bound
    numpy pass (a 2 MB scan: 0.05 ms from cache, ~0.15 ms from memory), where stdlib ``zlib.crc32`` and
    HDF5's fletcher32 filter cost about half the random-read speed (docs/datasets.md, "Integrity").
    Not a defence against tampering.
    """
    data = np.ascontiguousarray(a).reshape(-1).view(np.uint8)
    n = data.size // 8
    tail = data.size - n * 8  # 1-7 trailing bytes, zero-padded, end the last block (or make one)
    n_blocks = -(-(n + (tail > 0)) // _BLOCK_WORDS)
    if n_blocks == 0:
        return [0, 0]
    starts, weights = _blocks(n_blocks)
    words = data[: n * 8].view("<u8")
    blocks = np.add.reduceat(words, starts[: -(-n // _BLOCK_WORDS)]) if n else np.zeros(0, np.uint64)
    if tail:
        word = np.uint64(int.from_bytes(data[n * 8 :].tobytes(), "little"))
        if blocks.size == n_blocks:
            blocks[-1] += word
        else:
            blocks = np.append(blocks, word)
    return [int(np.add.reduce(blocks)), int(np.dot(blocks, weights))]


def _plain(value: Any) -> Any:
    return value.item() if isinstance(value, np.generic) else value


def _index_digest(f: h5py.File) -> str:
    """blake2b of the index datasets and the attributes (all but ``index_digest``): damage in the index shows."""
    h = hashlib.blake2b(digest_size=16)
    for name in _INDEX:
        if name not in f:
            h.update(f"no {name};".encode())
            continue
        data = f[name][()]
        if data.dtype.kind == "O":
            h.update(json.dumps([x.decode() if isinstance(x, bytes) else str(x) for x in data]).encode())
        else:
            h.update(f"{name}{data.dtype.str}{data.shape};".encode())
            h.update(np.ascontiguousarray(data).tobytes())
    attrs = {k: _plain(v) for k, v in f.attrs.items() if k != "index_digest"}
    h.update(json.dumps(attrs, sort_keys=True, default=str).encode())
    return h.hexdigest()


@dataclass
class CacheState:
    """What an existing cache file is: ``fresh``, ``stale`` (with a reason) — corrupt ones raise."""

    fresh: bool
    reason: str


def _corrupt(path: Path) -> DataError:
    return DataError(
        f"cache file {path} is corrupt or not an HDF5 file",
        hint="delete it and rerun `lidarseg prepare` (or pass --rebuild)",
    )


def open_checked(path: Path) -> h5py.File:
    """Open a cache file read-only; DataError if it is corrupt, foreign, damaged, or of another schema version."""
    try:
        f = h5py.File(path, "r")
    except OSError:
        raise _corrupt(path) from None
    try:
        if f.attrs.get("format") != FORMAT:
            raise DataError(
                f"{path} is not a lidarseg scan cache (foreign HDF5 file)",
                hint="move it out of the cache directory or pass --rebuild to replace it",
            )
        version = int(f.attrs.get("schema_version", 0))
        if version != SCHEMA_VERSION:
            raise StaleSchema(version, path)
        if f.attrs.get("index_digest") != _index_digest(f):
            raise DataError(
                f"the index of cache file {path} is damaged (its scan list, offsets, checksums or attributes "
                "do not match their digest)",
                hint=REBUILD_HINT,
            )
    except OSError:
        f.close()
        raise _corrupt(path) from None
    except BaseException:
        f.close()
        raise
    return f


class StaleSchema(DataError):
    """A lidarseg cache of another schema version (``prepare`` rebuilds it; readers refuse it)."""

    def __init__(self, version: int, path: Path) -> None:
        super().__init__(
            f"cache file {path} has schema version {version}, this lidarseg reads version {SCHEMA_VERSION}",
            hint="rebuild it with `lidarseg prepare` (it is rebuilt automatically)",
        )
        self.version = version


def check_fresh(
    path: Path, refs: list[ScanRef], info: DatasetInfo, read_scan: Callable[[ScanRef], Scan], deep: bool = True
) -> CacheState:
    """Compare a valid cache with its sources: scan list, label map, then size+mtime, then content hash."""
    with open_checked(path) as f:
        if f.attrs.get("label_map_hash") != info.label_map_hash():
            return CacheState(False, "the label mapping changed")
        ids = [s.decode() if isinstance(s, bytes) else s for s in f["scan_ids"][()]]
        if ids != [r.scan_id for r in refs]:
            return CacheState(False, f"the scan list changed ({len(ids)} cached, {len(refs)} on disk)")
        if bool(f.attrs["labelled"]) != (refs[0].label is not None):
            return CacheState(False, "the label folder appeared or disappeared")
        stat = f["stat"][()]
        digests = [d.decode() for d in f["digests"][()]]
    changed = [i for i, r in enumerate(refs) if _stat(r) != stat[i].tolist()]
    if not changed:
        return CacheState(True, "sources unchanged (size and mtime)")
    if not deep:
        return CacheState(False, f"{len(changed)} source file(s) have another size or mtime")
    for i in changed:
        try:
            digest = read_scan(refs[i]).digest
        except DataError:
            return CacheState(False, f"scan {refs[i].scan_id} changed and is now invalid")
        if digest != digests[i]:
            return CacheState(False, f"scan {refs[i].scan_id} changed")
    return CacheState(True, f"content unchanged ({len(changed)} file(s) touched)")


# ------------------------------------------------------------------------------------------------
# building

_worker_state: dict[str, Any] = {}


def _init_worker(read_scan: Callable[[ScanRef], Scan], lut: np.ndarray, map_hash: str, delay: float) -> None:
    _worker_state.update(read_scan=read_scan, lut=lut, map_hash=map_hash, delay=delay)


def _init_pool_worker(parent: int, *init: Any) -> None:
    """Pool initializer: :func:`_init_worker`, and exit once the parent is gone (a killed ``prepare`` leaves none)."""

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, name="lidarseg-parent-watch", daemon=True).start()
    _init_worker(*init)


def _shard_name(scan_id: str) -> str:
    return scan_id.replace("/", "_") + ".npz"


def _load_shard_meta(path: Path) -> dict[str, Any] | None:
    try:
        with np.load(path) as z:
            return json.loads(bytes(z["meta"]).decode())
    except Exception:  # a shard that cannot be read is simply redone
        return None


def _shard_scan(ref: ScanRef, parts: Path) -> dict[str, Any]:
    """Worker task: read + validate + map + hash one scan, write its shard; errors come back as data."""
    st = _worker_state
    try:
        if st["delay"]:
            time.sleep(st["delay"])
        stat = _stat(ref)
        scan = st["read_scan"](ref)
        meta = {
            "scan_id": ref.scan_id, "path": str(ref.points), "count": int(scan.points.shape[0]),
            "digest": scan.digest, "stat": stat, "map_hash": st["map_hash"], "labelled": scan.raw is not None,
        }  # fmt: skip
        arrays: dict[str, np.ndarray] = {
            "points": scan.points,
            "meta": np.frombuffer(json.dumps(meta).encode(), np.uint8),
        }
        if scan.raw is not None:
            arrays["raw"] = scan.raw
            arrays["labels"] = st["lut"][scan.raw & 0xFFFF]
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        target = parts / _shard_name(ref.scan_id)
        with replacing(target) as tmp:
            tmp.write_bytes(buf.getbuffer())
        return meta
    except LidarsegError as exc:
        return {"error": exc.message, "hint": exc.hint, "scan_id": ref.scan_id}


def mp_context() -> multiprocessing.context.BaseContext:
    """The multiprocessing context of reader pools: fork (fast), or spawn once torch (threads) is loaded."""
    if "torch" in sys.modules or sys.platform == "win32":
        return multiprocessing.get_context("spawn")
    return multiprocessing.get_context("fork")


def _run(tasks: list[ScanRef], parts: Path, workers: int, init: tuple[Any, ...]) -> Iterator[dict[str, Any]]:
    """Shard every task, yielding metadata as scans finish (parallel when workers > 1)."""
    if workers <= 1 or len(tasks) <= 1:
        _init_worker(*init)
        for ref in tasks:
            yield _shard_scan(ref, parts)
        return
    pool = ProcessPoolExecutor(
        max_workers=workers, mp_context=mp_context(), initializer=_init_pool_worker, initargs=(os.getpid(), *init)
    )
    try:
        pending: set[Future[dict[str, Any]]] = set()
        it = iter(tasks)
        for ref in it:  # keep a bounded window of work in flight
            pending.add(pool.submit(_shard_scan, ref, parts))
            if len(pending) >= workers * 4:
                break
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for fut in done:
                ref = next(it, None)
                if ref is not None:
                    pending.add(pool.submit(_shard_scan, ref, parts))
                yield fut.result()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def check_compression(compression: str) -> None:
    """ValueError (with the accepted names) unless ``compression`` is a filter the cache can write."""
    _layout(compression, 1, 0)


def _layout(compression: str, total: int, chunk_rows: int) -> tuple[int | None, dict[str, Any]]:
    """(chunk rows or None for contiguous, h5py filter kwargs) of a compression / chunking choice."""
    if compression == "none":
        filters: dict[str, Any] = {}
    elif compression == "lzf":
        filters = {"compression": "lzf"}
    elif compression.startswith("gzip"):
        filters = {"compression": "gzip", "compression_opts": int(compression[4:] or 1)}
    else:
        raise ValueError(f"unknown compression {compression!r} (none, lzf, gzip1..gzip9)")
    if compression == "none" and chunk_rows <= 0:
        return None, filters
    return max(1, min(total, chunk_rows if chunk_rows > 0 else 131072)), filters


def write_cache(
    path: Path,
    metas: list[dict[str, Any]],
    parts: Path,
    attrs: dict[str, Any],
    *,
    compression: str = DEFAULT_COMPRESSION,
    chunk_rows: int = 0,
) -> None:
    """Assemble shards into ``path`` via a temporary file in the same directory and ``os.replace``."""
    counts = np.array([m["count"] for m in metas], dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    total = int(offsets[-1])
    labelled = bool(metas[0]["labelled"])
    with replacing(path) as tmp, h5py.File(tmp, "w") as f:

        def create(name: str, shape: tuple[int, ...], dtype: Any) -> h5py.Dataset:
            rows, filters = _layout(compression, total, chunk_rows)
            chunks = None if rows is None else (rows, *shape[1:])
            return f.create_dataset(name, shape=shape, dtype=dtype, chunks=chunks, **filters)

        dpoints = create("points", (total, 4), np.float32)
        dlabels = create("labels", (total,), np.uint8) if labelled else None
        draw = create("raw_labels", (total,), np.uint32) if labelled else None
        sums = np.zeros((len(metas), 3 if labelled else 1, 2), dtype=np.uint64)
        for i, m in enumerate(metas):
            s, e = int(offsets[i]), int(offsets[i + 1])
            with np.load(parts / _shard_name(m["scan_id"])) as z:
                points = z["points"].astype(np.float32, copy=False)  # checksums are of the stored bytes
                dpoints[s:e] = points
                sums[i, 0] = _checksum(points)
                if dlabels is not None and draw is not None:
                    labels, raw = z["labels"].astype(np.uint8), z["raw"].astype(np.uint32, copy=False)
                    dlabels[s:e] = labels
                    draw[s:e] = raw
                    sums[i, 1], sums[i, 2] = _checksum(labels), _checksum(raw)
        f["checksums"] = sums
        f["offsets"] = offsets
        f["counts"] = counts
        strings = h5py.string_dtype()
        f.create_dataset("scan_ids", data=np.array([m["scan_id"] for m in metas], dtype=object), dtype=strings)
        f.create_dataset("paths", data=np.array([m["path"] for m in metas], dtype=object), dtype=strings)
        f["digests"] = np.array([m["digest"].encode() for m in metas], dtype="S32")
        f["stat"] = np.array([m["stat"] for m in metas], dtype=np.int64)
        for k, v in {
            **attrs,
            "format": FORMAT,
            "schema_version": SCHEMA_VERSION,
            "labelled": labelled,
            "toolbox_version": __version__,
            "scans": len(metas),
            "points": total,
            "compression": compression,
            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }.items():
            f.attrs[k] = v
        f.attrs["index_digest"] = _index_digest(f)


ProgressFactory = Callable[[str, int], Any]


def lock_path(path: Path) -> Path:
    """The lock file that one writer of cache file ``path`` holds (``<cache>.lock``, left in place)."""
    return path.with_name(path.name + ".lock")


@contextlib.contextmanager
def writer_lock(path: Path) -> Iterator[bool]:
    """Hold the one-writer lock of cache file ``path``; yields whether another process held it first.

    An OS lock (``flock`` through ``filelock``): the kernel drops it when its holder exits or is
    killed, so a lock file left behind never blocks a later run. Waiting is said once on stderr.
    """
    lock = FileLock(lock_path(path))
    waited = False
    try:
        lock.acquire(blocking=False)
    except Timeout:
        waited = True
        print(
            f"lidarseg: waiting for another process that is writing {path} (it holds {lock.lock_file}); "
            "its cache is reused when it is done",
            file=sys.stderr,
            flush=True,
        )
        lock.acquire()
    try:
        yield waited
    finally:
        lock.release()


def _identity(path: Path) -> tuple[int, int, int] | None:
    """(inode, size, mtime) of a file, None when absent: tells whether another process replaced it."""
    try:
        st = path.stat()
    except FileNotFoundError:
        return None
    return st.st_ino, st.st_size, st.st_mtime_ns


def _state(path: Path, refs: list[ScanRef], spec: CachedDataset) -> CacheState:
    try:
        return check_fresh(path, refs, spec.info, spec.read_scan)
    except StaleSchema as exc:
        return CacheState(False, f"schema version {exc.version} is not {SCHEMA_VERSION}")


def verify_cache(path: Path, info: DatasetInfo, split: str) -> list[str]:
    """Read a whole cache file and check every checksum: the damaged scans (``"<scan id> (<arrays>)"``).

    DataError when the file or its index is damaged (then no scan can be trusted).
    """
    src = CacheSource(path, info, split)
    try:
        return src.damage()
    finally:
        src.close()


def _damage_error(path: Path, damaged: list[str], scans: int) -> DataError:
    shown = ", ".join(damaged[:5]) + (f" and {len(damaged) - 5} more" if len(damaged) > 5 else "")
    return DataError(
        f"cache file {path} is damaged: {len(damaged)} of {scans} scans fail their checksums: {shown}",
        hint="rebuild it: rerun this `lidarseg prepare` command with --rebuild",
    )


def build_split_cache(
    spec: CachedDataset,
    cfg: Any,
    split: str,
    *,
    workers: int = 1,
    rebuild: bool = False,
    verify: bool = False,
    progress: ProgressFactory | None = None,
    compression: str = DEFAULT_COMPRESSION,
    chunk_rows: int = 0,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Make the cache of one split current: reuse it, or (re)build it resumably. Returns a summary.

    Building holds :func:`writer_lock`; a run that waited for another one reuses the cache that one
    wrote when it is fresh. ``verify`` reads the whole cache and checks every checksum: damage is a
    DataError listing the damaged scans, or with ``rebuild`` is reported (``summary["verify"]``) and
    rebuilt; the cache this returns is verified too.
    """
    t0 = time.perf_counter()
    refs = spec.list_scans(cfg, split)
    path = cache_path(spec, cfg, split, refs)
    summary: dict[str, Any] = {"dataset": spec.name, "split": split, "path": str(path), "scans": len(refs)}
    where = f"{spec.name} {split}"
    seen = _identity(path)
    state = _state(path, refs, spec) if seen is not None and not rebuild else None
    damaged: list[str] = []
    if verify and seen is not None and (rebuild or (state is not None and state.fresh)):
        try:
            damaged = verify_cache(path, spec.info, split)
        except DataError as exc:
            if not rebuild:
                raise
            damaged = [f"the whole file ({exc.message})"]
        if damaged and not rebuild:
            raise _damage_error(path, damaged, len(refs))
        if damaged and log:
            log(f"{where}: {path} is damaged ({len(damaged)} scan(s): {', '.join(damaged[:5])}); rebuilding it")

    def finish(status: str, **extra: Any) -> dict[str, Any]:
        if verify:
            if _identity(path) != seen:  # a file this run has not read through yet
                checked = verify_cache(path, spec.info, split)
                if checked:
                    raise _damage_error(path, checked, len(refs))
            summary["verify"] = {"checked_scans": len(refs), "damaged": damaged, "rebuilt": bool(damaged)}
            if log and status == "reused":
                log(f"{where}: verified all {len(refs)} scans of {path}: every checksum matches")
        with open_checked(path) as f:
            summary["points"] = int(f.attrs["points"])
        summary.update(status=status, seconds=time.perf_counter() - t0, bytes=path.stat().st_size, **extra)
        return summary

    if state is not None and state.fresh:
        return finish("reused", reason=state.reason, resumed_scans=0)
    path.parent.mkdir(parents=True, exist_ok=True)
    with writer_lock(path) as waited:
        now = _identity(path)
        if now is not None and now != seen:  # another process wrote the cache meanwhile
            other = _state(path, refs, spec)
            if other.fresh:
                return finish("reused", reason="written by another process while this one waited", resumed_scans=0)
            state = other
        status = "rebuilt" if now is not None and not rebuild else "built"  # --rebuild reports "built", as before
        if state is not None:
            summary["reason"] = state.reason
            if log and status == "rebuilt":
                log(f"{where}: rebuilding {path} ({state.reason})")
        elif waited and log:
            log(f"{where}: the other process left no fresh cache; building it")
        resumed = _build(spec, cfg, split, refs, path, workers, progress, compression, chunk_rows, log)
    return finish(status, resumed_scans=resumed)


def _build(
    spec: CachedDataset,
    cfg: Any,
    split: str,
    refs: list[ScanRef],
    path: Path,
    workers: int,
    progress: ProgressFactory | None,
    compression: str,
    chunk_rows: int,
    log: Callable[[str], None] | None,
) -> int:
    """Write ``path`` from the scans (resuming shards); call with :func:`writer_lock` held. Returns resumed scans."""
    for stale in path.parent.glob(f".{path.name}.tmp*"):  # temp files of killed writers (the lock says none runs)
        stale.unlink(missing_ok=True)
    info = spec.info
    parts = path.with_name(path.name + ".parts")
    parts.mkdir(exist_ok=True)
    map_hash = info.label_map_hash()
    metas: dict[str, dict[str, Any]] = {}
    todo: list[ScanRef] = []
    for ref in refs:  # resume: keep shards whose sources are unchanged
        shard = parts / _shard_name(ref.scan_id)
        meta = _load_shard_meta(shard) if shard.exists() else None
        if meta and meta["stat"] == _stat(ref) and meta["map_hash"] == map_hash:
            metas[ref.scan_id] = meta
        else:
            todo.append(ref)
    resumed = len(metas)
    if resumed and log:
        log(f"{spec.name} {split}: resuming, {resumed} of {len(refs)} scans already done")
    delay = float(os.environ.get(_DELAY_ENV, "0") or 0)
    bar = progress(f"{spec.name} {split}", len(refs)) if progress else None
    try:
        if bar:
            bar.advance(resumed)
        for meta in _run(todo, parts, workers, (spec.read_scan, info.raw_to_train, map_hash, delay)):
            if "error" in meta:
                raise DataError(meta["error"], hint=meta["hint"])
            metas[meta["scan_id"]] = meta
            if bar:
                bar.advance(1)
    finally:
        if bar:
            bar.close()
    ordered = [metas[r.scan_id] for r in refs]
    attrs = {
        "dataset": spec.name, "split": split, "label_map_hash": map_hash, "labels_kind": spec.cache_tag(cfg, split),
        "source_root": str(spec.resolve_root(cfg).resolve()),
        "sequences": json.dumps(sorted({r.scan_id.split("/")[0] for r in refs})),
    }  # fmt: skip
    write_cache(path, ordered, parts, attrs, compression=compression, chunk_rows=chunk_rows)
    shutil.rmtree(parts, ignore_errors=True)
    return resumed


def prepare_splits(
    spec: CachedDataset,
    cfg: Any,
    *,
    splits: list[str] | None = None,
    workers: int = 1,
    rebuild: bool = False,
    progress: ProgressFactory | None = None,
    log: Callable[[str], None] | None = None,
    **kw: Any,
) -> list[dict[str, Any]]:
    """Build (or reuse) the caches of the given splits (default: every configured split)."""
    names = splits or list(cfg.splits or spec.info.default_splits)
    return [
        build_split_cache(spec, cfg, s, workers=workers, rebuild=rebuild, progress=progress, log=log, **kw)
        for s in names
    ]


# ------------------------------------------------------------------------------------------------
# reading


class CacheSource:
    """Scan items of one split read from its cache file; opens the file lazily, once per process.

    Every read checks the scan's checksums (:func:`_checksum`) and raises a DataError naming the file
    and the scan on a mismatch; ``verify=False`` skips that (only the benchmark's side-by-side uses it).
    """

    from_cache = True

    def __init__(self, path: Path, info: DatasetInfo, split: str, *, verify: bool = True) -> None:
        self.path = Path(path)
        self.info = info
        self.split = split
        self.verify = verify
        with open_checked(self.path) as f:
            self.offsets = f["offsets"][()]
            self._ids = [s.decode() if isinstance(s, bytes) else s for s in f["scan_ids"][()]]
            self._paths = [s.decode() if isinstance(s, bytes) else s for s in f["paths"][()]]
            self._sums = f["checksums"][()].tolist()  # python ints: compared on every read
            self.labelled = bool(f.attrs["labelled"])
        self._pid: int | None = None
        self._h5: h5py.File | None = None
        self._dsets: tuple[Any, ...] = ()
        self._inherited: list[h5py.File] = []

    def __len__(self) -> int:
        return len(self._ids)

    def scan_ids(self) -> list[str]:
        return list(self._ids)

    def _handles(self) -> tuple[Any, ...]:
        if self._pid != os.getpid():  # first use in this process (e.g. a fresh data-loader worker)
            if self._h5 is not None:
                self._inherited.append(self._h5)  # never close/use a handle inherited across fork
            self._h5 = h5py.File(self.path, "r")
            f = self._h5
            self._dsets = (
                f["points"],
                f["labels"] if self.labelled else None,
                f["raw_labels"] if self.labelled else None,
            )
            self._pid = os.getpid()
        return self._dsets

    def _read(self, index: int) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """(points, raw labels, train labels) of scan ``index`` as stored; DataError if the file cannot be read."""
        points, labels, raw = self._handles()
        s, e = int(self.offsets[index]), int(self.offsets[index + 1])
        pts = np.empty((e - s, 4), dtype=np.float32)
        try:
            points.read_direct(pts, np.s_[s:e])
            if raw is None:
                return pts, None, None
            return pts, raw[s:e], labels[s:e]
        except OSError as exc:
            raise DataError(
                f"cache file {self.path} is damaged: scan {self._ids[index]} cannot be read ({exc})", hint=REBUILD_HINT
            ) from None

    def _damaged(self, index: int, pts: np.ndarray, raw: np.ndarray | None, labels: np.ndarray | None) -> list[str]:
        """The names of the arrays of scan ``index`` whose checksum does not match (empty when intact)."""
        sums = self._sums[index]
        bad = [] if _checksum(pts) == sums[0] else ["points"]
        if raw is not None and labels is not None:
            if _checksum(labels) != sums[1]:
                bad.append("labels")
            if _checksum(raw) != sums[2]:
                bad.append("raw_labels")
        return bad

    def __getitem__(self, index: int) -> dict[str, Any]:
        if not -len(self) <= index < len(self):
            raise IndexError(index)
        index %= len(self)
        pts, raw, labels = self._read(index)
        if self.verify and (bad := self._damaged(index, pts, raw, labels)):
            raise DataError(
                f"cache file {self.path} is damaged: scan {self._ids[index]} fails its checksum ({', '.join(bad)})",
                hint=REBUILD_HINT,
            )
        return make_item(self.info, self._ids[index], self._paths[index], pts, raw, labels)

    def damage(self) -> list[str]:
        """Read every scan and check its checksums: ``"<scan id> (<arrays>)"`` for each damaged scan."""
        found = []
        for i in range(len(self)):
            try:
                bad = self._damaged(i, *self._read(i))
            except DataError:
                bad = ["unreadable"]
            if bad:
                found.append(f"{self._ids[i]} ({', '.join(bad)})")
        return found

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state.update(_h5=None, _pid=None, _dsets=(), _inherited=[])
        return state

    def close(self) -> None:
        if self._h5 is not None and self._pid == os.getpid():
            self._h5.close()
        self._h5, self._pid, self._dsets = None, None, ()


class RawSource:
    """Scan items read straight from the data set's files (no cache): same items as :class:`CacheSource`."""

    from_cache = False

    def __init__(self, spec: CachedDataset, refs: list[ScanRef], split: str) -> None:
        self.read_scan = spec.read_scan  # a module-level function: picklable for spawned workers
        self.info = spec.info
        self.refs = refs
        self.split = split
        self.labelled = bool(refs) and refs[0].label is not None

    def __len__(self) -> int:
        return len(self.refs)

    def scan_ids(self) -> list[str]:
        return [r.scan_id for r in self.refs]

    def __getitem__(self, index: int) -> dict[str, Any]:
        ref = self.refs[index]
        scan = self.read_scan(ref)
        raw = None if scan.raw is None else scan.raw.copy()
        return make_item(self.info, ref.scan_id, str(ref.points), scan.points.copy(), raw)


def open_split(spec: CachedDataset, cfg: Any, split: str) -> CacheSource | RawSource:
    """A split's items: from its cache when ``cfg.cache`` and the cache is fresh, else from the raw files."""
    refs = spec.list_scans(cfg, split)
    if cfg.cache:
        path = cache_path(spec, cfg, split, refs)
        if path.exists():
            state = check_fresh(path, refs, spec.info, spec.read_scan, deep=False)
            if state.fresh:
                return CacheSource(path, spec.info, split)
            print(
                f"lidarseg: warning: cache {path} is stale ({state.reason}); reading raw files "
                f"(run `lidarseg prepare {spec.name}` to rebuild it)",
                file=sys.stderr,
            )
    return RawSource(spec, refs, split)
