"""Shared fixtures of the data tests: the real SemanticKITTI sample and small synthetic data sets."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from helpers import SEMANTICKITTI_ROOT, require_test_data

KITTI = SEMANTICKITTI_ROOT


@pytest.fixture
def kitti_root() -> Path:
    """The real SemanticKITTI sample of the repository (sequence 00, three scans); tests must not change it."""
    return require_test_data(KITTI / "sequences" / "00" / "velodyne").parents[2]


@pytest.fixture
def kitti_copy(kitti_root: Path, tmp_path: Path) -> Path:
    """A writable copy of the sample in tmp_path (for tests that break or change files)."""
    dst = tmp_path / "kitti"
    shutil.copytree(kitti_root / "sequences" / "00", dst / "sequences" / "00")
    return dst
