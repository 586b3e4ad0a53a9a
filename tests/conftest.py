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
