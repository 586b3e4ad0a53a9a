"""Shared fixtures; helper functions live in ``tests/helpers.py`` (on pytest's pythonpath)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def fake_site(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A directory put on sys.path (in-process) for fake plugin distributions."""
    site = tmp_path / "site"
    site.mkdir()
    monkeypatch.syspath_prepend(str(site))
    return site


@pytest.fixture(scope="session")
def minkunet_ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A MinkUNet-18-W16 checkpoint (``last.pt``) trained for 2 steps by ``lidarseg train`` on the real
    SemanticKITTI sample; trained once per session and shared by the CLI, API, ONNX and Rerun tests, which
    must leave it and its folder unchanged (write elsewhere, e.g. into ``tmp_path``)."""
    from helpers import train_on_kitti  # imports torch: only where the fixture is used

    return train_on_kitti(tmp_path_factory.mktemp("minkunet-ckpt"))


@pytest.fixture(scope="session")
def lidarseg_wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The toolbox's wheel, built once per session from this checkout (``pip wheel --no-deps
    --no-build-isolation``); installed by the fresh venvs of tests/plugins and tests/export."""
    out = tmp_path_factory.mktemp("lidarseg-wheel")
    cmd = [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", str(out), str(REPO)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, f"building the lidarseg wheel failed\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    (wheel,) = out.glob("lidarseg-*.whl")
    return wheel


@pytest.fixture(scope="session")
def minkunet_kitti_labels(minkunet_ckpt: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``lidarseg infer -c`` ``minkunet_ckpt`` on the real sequence 00 (``--format label``): the folder of its
    raw ``NNNNNN.label`` predictions; shared by the API and ONNX tests, which must leave it unchanged."""
    from helpers import KITTI_SEQ, require_test_data, run_cli

    out = tmp_path_factory.mktemp("minkunet-infer-label")
    args = ["infer", "-c", str(minkunet_ckpt), str(require_test_data(KITTI_SEQ)), "-o", str(out), "--format", "label"]
    proc = run_cli(*args, "--device", "cpu")
    assert proc.returncode == 0, proc.stderr
    return out / "sequences" / "00" / "predictions"
