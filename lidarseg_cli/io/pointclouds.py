"""Read user point clouds (PCD, PLY, NumPy, LAS/LAZ, KITTI ``.bin``) into the toolbox's ``[N, 4]`` layout.

Every reader yields named columns; :func:`to_points` maps them to float32 ``x, y, z, intensity``:

- ``x``, ``y``, ``z``: required (case-insensitive); non-finite coordinates are an error, or, with
  ``allow_nonfinite``, kept in place (labels must stay aligned with the file's points, so nothing is
  ever dropped: ``infer`` labels such points unlabelled).
- intensity: the first column named ``intensity``, ``reflectance``, ``remission``, ``reflectivity``,
  ``intensities`` or ``i`` (case-insensitive); absent -> 0.
- intensity scale (the models are trained on [0, 1]): values all within [0, 1] are kept; otherwise
  a maximum <= 255 means 8-bit and they are divided by 255; otherwise 16-bit, divided by 65535;
  then clipped to [0, 1].

Formats: ``.pcd`` (DATA ascii, binary and binary_compressed), ``.ply`` (ascii, binary little- and
big-endian; the ``vertex`` element), ``.npy`` (a structured array, or ``[N, >=3]`` = x, y, z[,
intensity]), ``.npz`` (a ``points`` array as for .npy, else one array per field), ``.las``/``.laz``
(needs the optional ``laspy``; ``.laz`` also a LAZ backend such as ``lazrs``), ``.bin`` (KITTI
float32 x 4: x, y, z, remission; ``*.pcd.bin`` = nuScenes float32 x 5). Malformed files raise a
one-line :class:`~lidarseg_cli.errors.DataError` (exit 4). numpy-only.
"""

from __future__ import annotations

import io
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from lidarseg_cli.errors import DataError, UsageError
from lidarseg_cli.io.atomic import replacing

INTENSITY_ALIASES: tuple[str, ...] = ("intensity", "reflectance", "remission", "reflectivity", "intensities", "i")
FORMATS: dict[str, str] = {
    ".pcd": "pcd", ".ply": "ply", ".npy": "npy", ".npz": "npz", ".las": "las", ".laz": "las", ".bin": "bin",
}  # fmt: skip
"""File suffix -> reader."""


@dataclass(frozen=True)
class PointCloud:
    """A decoded file: ``points`` float32 [N, 4] (x, y, z, intensity in [0, 1]) and where they came from."""

    path: Path
    format: str
    points: np.ndarray
    fields: tuple[str, ...]
    intensity_field: str | None
    intensity_scale: float

    def __len__(self) -> int:
        return int(self.points.shape[0])


def _fail(path: Path, what: str, hint: str) -> DataError:
    return DataError(f"point cloud {path} {what}", hint=hint)


def file_format(path: str | os.PathLike[str]) -> str:
    """The reader of a path by its suffix; UsageError for an unknown one."""
    p = Path(path)
    fmt = FORMATS.get(p.suffix.lower())
    if fmt is None:
        raise UsageError(
            f"unsupported point-cloud file {p} (suffix {p.suffix or 'none'})",
            hint=f"use one of: {', '.join(sorted(FORMATS))}",
        )
    return fmt


def read_pointcloud(path: str | os.PathLike[str], *, allow_nonfinite: bool = False) -> PointCloud:
    """Read any supported file into a :class:`PointCloud` (field mapping and intensity rule in the module doc).

    ``allow_nonfinite`` keeps points with NaN/inf coordinates (the missing returns of an organised
    cloud) in place instead of refusing the file; their intensity is 0.
    """
    p = Path(path)
    fmt = file_format(p)
    if fmt == "las":
        columns = _read_las(p)
    else:
        try:
            data = p.read_bytes()
        except FileNotFoundError:
            raise DataError(f"point cloud {p} does not exist", hint="check the path") from None
        except OSError as exc:
            raise DataError(f"cannot read point cloud {p}: {exc.strerror}", hint="check permissions") from None
        reader = {"pcd": _read_pcd, "ply": _read_ply, "npy": _read_npy, "npz": _read_npz, "bin": _read_bin}[fmt]
        columns = reader(p, data)
    return to_points(columns, p, fmt, allow_nonfinite=allow_nonfinite)


def normalize_intensity(values: np.ndarray) -> tuple[np.ndarray, float]:
    """Intensity in [0, 1] and the factor applied (1, 1/255 or 1/65535; see the module doc)."""
    v = np.asarray(values, dtype=np.float64)
    top = float(v.max()) if v.size else 0.0
    low = float(v.min()) if v.size else 0.0
    scale = 1.0 if (top <= 1.0 and low >= 0.0) else (1.0 / 255.0 if top <= 255.0 else 1.0 / 65535.0)
    return np.clip(v * scale, 0.0, 1.0).astype(np.float32), scale


def to_points(columns: dict[str, np.ndarray], path: Path, fmt: str, *, allow_nonfinite: bool = False) -> PointCloud:
    """Named columns -> :class:`PointCloud`: pick x, y, z and an intensity alias, check and scale them."""
    lower: dict[str, str] = {}
    for name in columns:
        lower.setdefault(name.lower(), name)
    missing = [c for c in "xyz" if c not in lower]
    if missing:
        found = ", ".join(columns) or "none"
        raise _fail(path, f"has no {'/'.join(missing)} field (fields: {found})", "name the coordinate fields x, y, z")
    xyz = [np.asarray(columns[lower[c]]).reshape(-1) for c in "xyz"]
    n = xyz[0].size
    if any(a.size != n for a in xyz):
        raise _fail(path, "has x, y and z columns of different lengths", "the file is inconsistent; re-export it")
    ifield = next((lower[a] for a in INTENSITY_ALIASES if a in lower), None)
    points = np.zeros((n, 4), dtype=np.float32)
    for k, a in enumerate(xyz):
        points[:, k] = a
    bad = ~np.isfinite(points[:, :3]).all(axis=1)
    if bad.any() and not allow_nonfinite:
        raise _fail(
            path,
            f"has {int(bad.sum())} point(s) with NaN or infinite coordinates",
            "remove them first (e.g. the empty returns of an organised cloud) so labels stay aligned",
        )
    scale = 1.0
    if ifield is not None:
        raw = np.asarray(columns[ifield], dtype=np.float64)
        raw = raw.reshape(n, -1)[:, 0] if n else raw.reshape(0)  # first value of a COUNT > 1 field
        raw = np.where(np.isfinite(raw) & ~bad, raw, 0.0)
        points[:, 3], scale = normalize_intensity(raw)
    return PointCloud(path, fmt, points, tuple(columns), ifield, scale)


def _struct_columns(arr: np.ndarray) -> dict[str, np.ndarray]:
    assert arr.dtype.names is not None
    return {name: arr[name] for name in arr.dtype.names}


def _matrix_columns(path: Path, arr: np.ndarray, what: str) -> dict[str, np.ndarray]:
    if arr.dtype.names:
        return _struct_columns(arr.reshape(-1))
    if arr.ndim != 2 or arr.shape[1] < 3 or not np.issubdtype(arr.dtype, np.number):
        raise _fail(
            path, f"{what} has shape {arr.shape} and dtype {arr.dtype}", "store a numeric [N, >=3] array: x, y, z[, i]"
        )
    names = ["x", "y", "z", "intensity"][: min(arr.shape[1], 4)]
    return {name: arr[:, k] for k, name in enumerate(names)}


# ------------------------------------------------------------------------------------------------
# NumPy, KITTI .bin


def _read_npy(path: Path, data: bytes) -> dict[str, np.ndarray]:
    try:
        arr = np.load(io.BytesIO(data), allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise _fail(path, f"is not a valid .npy file ({exc})", "save it with numpy.save") from None
    return _matrix_columns(path, arr, "the array")


def _read_npz(path: Path, data: bytes) -> dict[str, np.ndarray]:
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (ValueError, OSError, EOFError) as exc:
        raise _fail(path, f"is not a valid .npz file ({exc})", "save it with numpy.savez") from None
    if "points" in arrays:
        return _matrix_columns(path, arrays["points"], "its 'points' array")
    return arrays


def _read_bin(path: Path, data: bytes) -> dict[str, np.ndarray]:
    dims = 5 if path.name.lower().endswith(".pcd.bin") else 4
    if not data or len(data) % (4 * dims):
        raise _fail(
            path,
            f"has {len(data)} bytes, not a non-zero multiple of {4 * dims} (float32 x {dims})",
            "the file is truncated or not a KITTI (x, y, z, remission) / nuScenes .pcd.bin scan",
        )
    arr = np.frombuffer(data, dtype=np.float32).reshape(-1, dims)
    names = ["x", "y", "z", "intensity", "ring"][:dims]
    return {name: arr[:, k] for k, name in enumerate(names)}


# ------------------------------------------------------------------------------------------------
# PCD


_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8",
              ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}  # fmt: skip


def _read_pcd(path: Path, data: bytes) -> dict[str, np.ndarray]:
    hint = "the PCD header is malformed; re-export the file (see the PCD v0.7 format)"
    header: dict[str, list[str]] = {}
    pos = 0
    while True:
        end = data.find(b"\n", pos)
        if end < 0:
            raise _fail(path, "has no DATA line in its header", hint)
        line = data[pos:end].decode("ascii", "replace").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        header[key.upper()] = values
        if key.upper() == "DATA":
            break
    for key in ("FIELDS", "SIZE", "TYPE"):
        if key not in header:
            raise _fail(path, f"has no {key} line in its header", hint)
    fields, sizes, types = header["FIELDS"], header["SIZE"], header["TYPE"]
    counts = header.get("COUNT", ["1"] * len(fields))
    if not len(fields) == len(sizes) == len(types) == len(counts):
        raise _fail(path, f"header lists {len(fields)} FIELDS but {len(sizes)} SIZE / {len(types)} TYPE values", hint)
    try:
        n = int(header["POINTS"][0]) if "POINTS" in header else int(header["WIDTH"][0]) * int(header["HEIGHT"][0])
        dtype_fields = []
        for k, (name, size, typ, count) in enumerate(zip(fields, sizes, types, counts, strict=True)):
            code = _PCD_TYPES[(typ.upper(), int(size))]
            unique = name if name != "_" else f"_pad{k}"
            dtype_fields.append((unique, code) if int(count) == 1 else (unique, code, (int(count),)))
        dtype = np.dtype(dtype_fields)
    except (KeyError, ValueError, IndexError):
        raise _fail(path, "has invalid SIZE/TYPE/COUNT/POINTS values in its header", hint) from None
    mode = (header["DATA"] or ["?"])[0].lower()
    body = data[pos:]
    if mode == "ascii":
        arr = _ascii_records(path, body.decode("ascii", "replace").split(), n, dtype)
    elif mode == "binary":
        if len(body) < n * dtype.itemsize:
            raise _fail(path, f"is truncated: {len(body)} data bytes for {n} points of {dtype.itemsize} bytes",
                        "re-export or re-copy the file")  # fmt: skip
        arr = np.frombuffer(body, dtype=dtype, count=n)
    elif mode == "binary_compressed":
        arr = _pcd_compressed(path, body, n, dtype)
    else:
        raise _fail(path, f"has an unknown DATA mode {mode!r}", "use ascii, binary or binary_compressed")
    return {name: arr[name] for name in dtype.names or () if not name.startswith("_pad")}


def _ascii_records(path: Path, tokens: list[str], n: int, dtype: np.dtype) -> np.ndarray:
    width = sum(int(np.prod(dtype[name].shape)) if dtype[name].shape else 1 for name in dtype.names or ())
    if len(tokens) < n * width:
        raise _fail(path, f"is truncated: {len(tokens)} values for {n} points of {width} values",
                    "re-export or re-copy the file")  # fmt: skip
    try:
        values = np.array(tokens[: n * width], dtype=np.float64).reshape(n, width)
    except ValueError:
        raise _fail(path, "has a non-numeric value in its data", "re-export the file") from None
    arr = np.zeros(n, dtype=dtype)
    col = 0
    for name in dtype.names or ():
        w = int(np.prod(dtype[name].shape)) if dtype[name].shape else 1
        arr[name] = values[:, col] if w == 1 else values[:, col : col + w]
        col += w
    return arr


def _pcd_compressed(path: Path, body: bytes, n: int, dtype: np.dtype) -> np.ndarray:
    """binary_compressed: uint32 sizes, then LZF of the columns stored one after another (field-major)."""
    if len(body) < 8:
        raise _fail(path, "is truncated (no compressed-size words)", "re-export or re-copy the file")
    csize, usize = (int(v) for v in np.frombuffer(body[:8], dtype="<u4"))
    if len(body) < 8 + csize:
        raise _fail(path, f"is truncated: {len(body) - 8} of {csize} compressed bytes", "re-export or re-copy the file")
    raw = lzf_decompress(body[8 : 8 + csize], usize, path)
    if len(raw) != n * dtype.itemsize:
        raise _fail(path, f"decompresses to {len(raw)} bytes, not {n} points x {dtype.itemsize}", "re-export it")
    arr = np.zeros(n, dtype=dtype)
    offset = 0
    for name in dtype.names or ():
        sub = dtype[name]
        size = n * sub.itemsize
        arr[name] = np.frombuffer(raw[offset : offset + size], dtype=sub.base).reshape(n, *sub.shape)
        offset += size
    return arr


def lzf_decompress(src: bytes, expected: int, path: Path | None = None) -> bytes:
    """Decode LZF (liblzf, as used by PCD binary_compressed); DataError on corrupt input."""
    out = bytearray()
    i, n = 0, len(src)
    where = path if path is not None else Path("<lzf>")
    while i < n:
        ctrl = src[i]
        i += 1
        if ctrl < 32:  # literal run of ctrl + 1 bytes
            run = ctrl + 1
            if i + run > n:
                raise _fail(where, "has corrupt compressed data (literal past the end)", "re-export the file")
            out += src[i : i + run]
            i += run
            continue
        length = ctrl >> 5
        if length == 7:
            if i >= n:
                raise _fail(where, "has corrupt compressed data", "re-export the file")
            length += src[i]
            i += 1
        if i >= n:
            raise _fail(where, "has corrupt compressed data", "re-export the file")
        ref = len(out) - ((ctrl & 0x1F) << 8) - src[i] - 1
        i += 1
        length += 2
        if ref < 0:
            raise _fail(where, "has corrupt compressed data (back-reference before the start)", "re-export the file")
        if ref + length <= len(out):
            out += out[ref : ref + length]
        else:  # overlapping copy: byte by byte
            for k in range(length):
                out.append(out[ref + k])
    if len(out) != expected:
        raise _fail(where, f"decompresses to {len(out)} bytes, the header says {expected}", "re-export the file")
    return bytes(out)


# ------------------------------------------------------------------------------------------------
# PLY


_PLY_TYPES = {"char": "i1", "uchar": "u1", "short": "i2", "ushort": "u2", "int": "i4", "uint": "u4", "float": "f4",
              "double": "f8", "int8": "i1", "uint8": "u1", "int16": "i2", "uint16": "u2", "int32": "i4",
              "uint32": "u4", "float32": "f4", "float64": "f8"}  # fmt: skip


def _read_ply(path: Path, data: bytes) -> dict[str, np.ndarray]:
    hint = "the PLY header is malformed; re-export the file"
    match = re.search(rb"end_header\r?\n", data)
    if not data.startswith(b"ply") or match is None:
        raise _fail(path, "is not a PLY file (no 'ply' magic or no end_header)", hint)
    lines = data[: match.start()].decode("ascii", "replace").splitlines()[1:]
    body = data[match.end() :]
    fmt = None
    elements: list[tuple[str, int, list[tuple[str, str | None]]]] = []
    for line in lines:
        parts = line.split()
        if not parts or parts[0] in ("comment", "obj_info"):
            continue
        try:
            if parts[0] == "format":
                fmt = parts[1]
            elif parts[0] == "element":
                elements.append((parts[1], int(parts[2]), []))
            elif parts[0] == "property" and parts[1] == "list":
                elements[-1][2].append((parts[4], None))
            elif parts[0] == "property":
                elements[-1][2].append((parts[2], _PLY_TYPES[parts[1]]))
            else:
                raise ValueError(parts[0])
        except (IndexError, KeyError, ValueError):
            raise _fail(path, f"has an invalid header line {line.strip()!r}", hint) from None
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise _fail(path, f"has an unknown format {fmt!r}", "use ascii, binary_little_endian or binary_big_endian")
    names = [e[0] for e in elements]
    if "vertex" not in names:
        raise _fail(path, f"has no vertex element (elements: {', '.join(names) or 'none'})", hint)
    before = elements[: names.index("vertex")]
    _, n, props = elements[names.index("vertex")]
    if any(t is None for _, t in props):
        raise _fail(
            path, "has a list property in its vertex element", "export the vertices with scalar properties only"
        )
    if fmt == "ascii":
        text = body.decode("ascii", "replace").splitlines()
        skip = sum(count for _, count, _ in before)
        rows = [ln.split() for ln in text[skip : skip + n]]
        if len(rows) < n or any(len(r) < len(props) for r in rows):
            raise _fail(path, f"is truncated: fewer than {n} complete vertex lines", "re-export or re-copy the file")
        try:
            values = np.array([r[: len(props)] for r in rows], dtype=np.float64).reshape(n, len(props))
        except ValueError:
            raise _fail(path, "has a non-numeric vertex value", "re-export the file") from None
        return {name: values[:, k].astype(t) for k, (name, t) in enumerate(props)}
    order = "<" if fmt == "binary_little_endian" else ">"
    offset = 0
    for ename, count, eprops in before:
        if any(t is None for _, t in eprops):
            raise _fail(path, f"has list properties in element {ename!r} before the vertices", "write vertices first")
        offset += count * np.dtype([(p, order + str(t)) for p, t in eprops]).itemsize
    dtype = np.dtype([(p, order + str(t)) for p, t in props])
    if len(body) < offset + n * dtype.itemsize:
        raise _fail(path, f"is truncated: {len(body)} data bytes for {n} vertices", "re-export or re-copy the file")
    arr = np.frombuffer(body, dtype=dtype, count=n, offset=offset)
    return {name: arr[name] for name in dtype.names or ()}


# ------------------------------------------------------------------------------------------------
# LAS / LAZ


def _read_las(path: Path) -> dict[str, np.ndarray]:
    try:
        import laspy
    except ImportError:
        raise DataError(
            f"reading {path.suffix} files needs the optional package laspy",
            hint="pip install 'lidarseg[las]' (for .laz also a LAZ backend: pip install 'laspy[lazrs]')",
        ) from None
    if not path.exists():
        raise DataError(f"point cloud {path} does not exist", hint="check the path")
    try:
        las = laspy.read(str(path))
    except Exception as exc:  # laspy raises many types for bad files (LaspyException, ValueError, ...)
        msg = " ".join(str(exc).split()) or type(exc).__name__
        raise _fail(path, f"is not a readable LAS/LAZ file ({msg})", "re-export it or install a LAZ backend") from None
    columns = {"x": np.asarray(las.x), "y": np.asarray(las.y), "z": np.asarray(las.z)}
    if "intensity" in set(las.point_format.dimension_names):
        columns["intensity"] = np.asarray(las.intensity)
    return columns


# ------------------------------------------------------------------------------------------------
# labels next to the input


def labels_path(path: str | os.PathLike[str], fmt: Literal["npy", "label"] = "npy") -> Path:
    """``<stem>.labels.npy`` (or ``<stem>.label``) next to ``path``; ``x.pcd.bin`` has the stem ``x``."""
    p = Path(path)
    name = p.name
    stem = name[: -len(".pcd.bin")] if name.lower().endswith(".pcd.bin") else p.stem
    return p.with_name(f"{stem}.labels.npy" if fmt == "npy" else f"{stem}.label")


def write_labels(
    path: str | os.PathLike[str],
    labels: np.ndarray,
    fmt: Literal["npy", "label"] = "npy",
    *,
    num_points: int | None = None,
) -> Path:
    """Write per-point labels next to the input file ``path`` and return the written file.

    ``npy``: ``<stem>.labels.npy``, uint8 [N] (train ids, 255 = ignore). ``label``: ``<stem>.label``,
    uint32 [N], the SemanticKITTI layout (e.g. raw ids from ``info.train_to_raw``). ``num_points``
    checks the count against the input's. Atomic (temporary file + rename).
    """
    arr = np.asarray(labels)
    if arr.ndim != 1 or not np.issubdtype(arr.dtype, np.integer):
        raise UsageError(f"labels must be a 1-D integer array, got shape {arr.shape} and dtype {arr.dtype}")
    if num_points is not None and arr.size != num_points:
        raise UsageError(f"{arr.size} labels for {num_points} points of {path}")
    target = labels_path(path, fmt)
    if fmt == "npy":
        if arr.size and (arr.min() < 0 or arr.max() > 255):
            raise UsageError("labels for .labels.npy must be in 0..255 (train ids, 255 = ignore)")
        buf = io.BytesIO()
        np.save(buf, arr.astype(np.uint8))
        data = buf.getvalue()
    elif fmt == "label":
        if arr.size and arr.min() < 0:
            raise UsageError("labels for .label files must be non-negative (uint32)")
        data = arr.astype(np.uint32).tobytes()
    else:
        raise UsageError(f"unknown label format {fmt!r}", hint="use npy or label")
    with replacing(target) as tmp:
        tmp.write_bytes(data)
    return target
