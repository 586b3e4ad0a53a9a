"""Independent writers of the custom point-cloud formats (PCD with its LZF, PLY, LAS/LAZ), for the tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def lzf_compress(data: bytes) -> bytes:
    """A small greedy LZF encoder (literal runs + back-references via a 3-byte hash), for the tests."""
    out, lit, table, i, n = bytearray(), bytearray(), {}, 0, len(data)

    def flush() -> None:
        for s in range(0, len(lit), 32):
            chunk = lit[s : s + 32]
            out.append(len(chunk) - 1)
            out.extend(chunk)
        lit.clear()

    while i < n:
        key = data[i : i + 3]
        ref = table.get(key) if len(key) == 3 else None
        table[key] = i
        if ref is not None and 0 < i - ref <= 8192:
            length = 3
            while i + length < n and length < 264 and data[ref + length] == data[i + length]:
                length += 1
            flush()
            off, ln = i - ref - 1, length - 2
            if ln < 7:
                out.append((ln << 5) | (off >> 8))
            else:
                out += bytes([(7 << 5) | (off >> 8), ln - 7])
            out.append(off & 0xFF)
            i += length
        else:
            lit.append(data[i])
            i += 1
    flush()
    return bytes(out)


def write_pcd(path: Path, pts: np.ndarray, mode: str, intensity: str = "intensity") -> None:
    n = len(pts)
    rgb = np.arange(n, dtype=np.uint32)  # an extra field the reader must carry past
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
        f"FIELDS x y z {intensity} rgb\nSIZE 4 4 4 4 4\nTYPE F F F F U\nCOUNT 1 1 1 1 1\n"
        f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {mode}\n"
    )
    rec = np.zeros(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("i", "<f4"), ("rgb", "<u4")])
    rec["x"], rec["y"], rec["z"], rec["i"], rec["rgb"] = pts[:, 0], pts[:, 1], pts[:, 2], pts[:, 3], rgb
    if mode == "ascii":
        body = "".join(f"{a!r} {b!r} {c!r} {d!r} {e}\n" for a, b, c, d, e in rec.tolist()).encode()
    elif mode == "binary":
        body = rec.tobytes()
    else:
        raw = b"".join(np.ascontiguousarray(rec[name]).tobytes() for name in rec.dtype.names)
        comp = lzf_compress(raw)
        body = np.array([len(comp), len(raw)], dtype="<u4").tobytes() + comp
    path.write_bytes(header.encode() + body)


def write_ply(path: Path, pts: np.ndarray, fmt: str, intensity_name: str = "reflectance") -> None:
    n = len(pts)
    header = [
        "ply", f"format {fmt} 1.0", "comment written by the tests", "element camera 1", "property float fx",
        f"element vertex {n}", "property float x", "property float y", "property double z",
        f"property uchar {intensity_name}", "element face 1", "property list uchar int vertex_indices", "end_header",
    ]  # fmt: skip
    inten = np.round(pts[:, 3] * 255).astype(np.uint8)
    if fmt == "ascii":
        body = "500.0\n" + "".join(
            f"{x!r} {y!r} {float(z)!r} {i}\n" for (x, y, z, _), i in zip(pts.tolist(), inten, strict=True)
        )
        body += "3 0 1 2\n"
        data = body.encode()
    else:
        o = "<" if fmt == "binary_little_endian" else ">"
        rec = np.zeros(n, dtype=[("x", o + "f4"), ("y", o + "f4"), ("z", o + "f8"), ("r", "u1")])
        rec["x"], rec["y"], rec["z"], rec["r"] = pts[:, 0], pts[:, 1], pts[:, 2], inten
        data = (
            np.array([500.0], dtype=o + "f4").tobytes()
            + rec.tobytes()
            + b"\x03"
            + np.arange(3, dtype=o + "i4").tobytes()
        )
    path.write_bytes(("\n".join(header) + "\n").encode() + data)


def write_las(path: Path, pts: np.ndarray, *, scale: float = 0.0001, intensity: np.ndarray | None = None) -> None:
    """``.las`` / ``.laz`` (by suffix; LAZ needs lazrs) with point format 3; intensity uint16 (default ``i·65535``)."""
    import laspy

    header = laspy.LasHeader(point_format=3, version="1.2")
    header.scales = np.array([scale, scale, scale])
    header.offsets = np.zeros(3)
    las = laspy.LasData(header)
    las.x, las.y, las.z = (pts[:, k].astype(np.float64) for k in range(3))
    las.intensity = np.round(pts[:, 3] * 65535).astype(np.uint16) if intensity is None else intensity
    las.write(path)
