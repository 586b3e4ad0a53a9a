"""The scan that ``bench-backend``, ``profile`` and ``augment preview`` run on when none is given.

The real SemanticKITTI samples may not be redistributed in a wheel (CC BY-NC-SA), so the package
ships no real scan. Its default is a scan of the built-in synthetic street generator instead: a
64-beam HDL-64E-like sweep, deterministic (fixed seed and generator version), generated on the fly
in about 0.1 s. Its size at 0.05 m is close to the real SemanticKITTI 00/000000 that docs/ quotes
(88,423 voxels and 348,631 submanifold 3×3×3 neighbour pairs, against 91,767 and 346,221), so
timings on it are comparable; ``tests/bench/test_default_scan.py`` keeps it within 25 %.

Every JSON document of these commands names its scan (``BenchScan.name``): the file path, or
``builtin:synthetic-hdl64/...``. numpy-only module.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lidarseg_cli.errors import DataError

BUILTIN_SEED: tuple[int, int, int] = (2026, 0, 36)
"""Generator seed of the default scan; ``BUILTIN_SEED[2] + 1`` is its second scan (for mixing)."""


@dataclass(frozen=True)
class BenchScan:
    """One scan to time or preview on: points float32 [N, 4], raw uint32 label words or None."""

    name: str
    points: np.ndarray
    raw: np.ndarray | None
    path: Path | None = None

    @property
    def builtin(self) -> bool:
        return self.path is None


def builtin_scan(index: int = 0) -> BenchScan:
    """The built-in synthetic scan (``index`` 1 is a second, different scene of the same street)."""
    from lidarseg_cli.datasets.synthetic import GENERATOR_VERSION, generate_scan

    seed = [BUILTIN_SEED[0], BUILTIN_SEED[1], BUILTIN_SEED[2] + index]
    points, raw = generate_scan(seed)
    name = f"builtin:synthetic-hdl64/v{GENERATOR_VERSION}/seed-{'-'.join(map(str, seed))}"
    return BenchScan(name=name, points=points, raw=raw)


def read_scan_file(path: Path, *, what: str = "benchmark") -> BenchScan:
    """A SemanticKITTI ``.bin`` (float32 x, y, z, remission); one-line DataError when unusable."""
    if not path.is_file():
        raise DataError(
            f"{what} scan not found: {path}", hint="pass --scan PATH to a SemanticKITTI .bin, or omit --scan"
        )
    data = path.read_bytes()
    if not data or len(data) % 16:
        raise DataError(
            f"{what} scan {path} has {len(data)} bytes, not a positive multiple of 16 (float32 x, y, z, remission)",
            hint="pass a SemanticKITTI .bin file",
        )
    points = np.frombuffer(data, dtype=np.float32).reshape(-1, 4)
    finite = np.isfinite(points).all(axis=1)
    if not finite.all():
        points = points[finite]
    return BenchScan(name=str(path.resolve()), points=points.copy(), raw=None, path=path.resolve())


def bench_scan(path: Path | None, *, what: str = "benchmark") -> BenchScan:
    """``path`` when given, else the built-in scan."""
    return builtin_scan() if path is None else read_scan_file(Path(path), what=what)
