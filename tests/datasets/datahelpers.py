"""Helpers of the data tests (imported by test modules; not a conftest)."""

from __future__ import annotations

from pathlib import Path


def make_layout(root: Path, seq: str, scans: dict[str, tuple[bytes, bytes | None]]) -> Path:
    """Write a tiny SemanticKITTI layout: scan stem -> (.bin bytes, .label bytes or None for no labels/)."""
    for stem, (pts, lab) in scans.items():
        vel = root / "sequences" / seq / "velodyne"
        vel.mkdir(parents=True, exist_ok=True)
        (vel / f"{stem}.bin").write_bytes(pts)
        if lab is not None:
            labd = root / "sequences" / seq / "labels"
            labd.mkdir(parents=True, exist_ok=True)
            (labd / f"{stem}.label").write_bytes(lab)
    return root
