"""Shared fixtures of the data tests: the real SemanticKITTI sample and small synthetic data sets."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

SHARED = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"
KITTI = SHARED / "semantickitti"


@pytest.fixture
def kitti_root() -> Path:
    """The read-only shared SemanticKITTI sample (sequence 00, three scans)."""
    if not (KITTI / "sequences" / "00" / "velodyne").is_dir():
        pytest.skip(f"shared SemanticKITTI sample not found at {KITTI}")
    return KITTI


@pytest.fixture
def kitti_copy(kitti_root: Path, tmp_path: Path) -> Path:
    """A writable copy of the shared sample in tmp_path (for tests that break or change files)."""
    dst = tmp_path / "kitti"
    shutil.copytree(kitti_root / "sequences" / "00", dst / "sequences" / "00")
    return dst
