"""Shared fixtures; helper functions live in ``tests/helpers.py`` (on pytest's pythonpath)."""

from __future__ import annotations

from pathlib import Path

import pytest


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
