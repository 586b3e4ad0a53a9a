"""Fixtures of the augmentation tests: real SemanticKITTI scans and the built-in entry points.

Until the root pyproject.toml registers the built-in augmentations, they are registered here
through a fake ``*.dist-info`` (exactly what pip would leave behind) for this test package only.
"""

from __future__ import annotations

import importlib
import os
import sys
from collections.abc import Iterator

import pytest
from aughelpers import SEQ, load_scan
from helpers import require_test_data

from lidarseg_cli.augmentations import BUILTIN_AUGMENTATIONS
from lidarseg_cli.augmentations.base import Scan


@pytest.fixture(scope="package", autouse=True)
def builtin_augmentations(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str | None]:
    """Make the built-in augmentations discoverable; yields the extra sys.path entry (None if installed)."""
    from lidarseg_cli.plugins import PluginRegistry

    if set(BUILTIN_AUGMENTATIONS) <= set(PluginRegistry(warn=False).names("augmentations")):
        yield None
        return
    from helpers import make_fake_distribution

    site = tmp_path_factory.mktemp("aug-site")
    entry_points = {"lidarseg.augmentations": BUILTIN_AUGMENTATIONS}
    make_fake_distribution(site, "lidarseg-augmentations-dev", "0.0.0", entry_points)
    sys.path.insert(0, str(site))
    importlib.invalidate_caches()
    old = os.environ.get("PYTHONPATH")
    os.environ["PYTHONPATH"] = os.pathsep.join([str(site), *([old] if old else [])])
    yield str(site)
    sys.path.remove(str(site))
    if old is None:
        os.environ.pop("PYTHONPATH", None)
    else:
        os.environ["PYTHONPATH"] = old
    importlib.invalidate_caches()


@pytest.fixture(scope="session")
def scans() -> list[Scan]:
    """The three real SemanticKITTI scans (points float32 [N, 4], train-id labels, instance ids)."""
    require_test_data(SEQ / "velodyne" / "000002.bin")
    return [load_scan(i) for i in range(3)]
