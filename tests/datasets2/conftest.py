"""Fixtures of the nuScenes / ScribbleKITTI / point-cloud tests, including the nuscenes-devkit referee.

The devkit pins numpy < 2, so it lives in its own venv, ``REPO/.venv-devkit`` (built on first use from
PyPI, about a minute; reused afterwards), and answers through ``referee.py`` by subprocess (JSON in and
out). Where it cannot be built the devkit tests skip with the reason, except in CI (``CI=true``), where
they fail.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from helpers import SEMANTICKITTI_ROOT, require_test_data

REPO = Path(__file__).resolve().parents[2]
DEVKIT_VENV = REPO / ".venv-devkit"
DEVKIT_SPEC = "nuscenes-devkit==1.2.0"
MARKER = DEVKIT_VENV / "lidarseg-devkit.json"
REFEREE = Path(__file__).resolve().parent / "referee.py"
KITTI = SEMANTICKITTI_ROOT


def _venv_python(venv: Path) -> Path:
    return venv / ("Scripts/python.exe" if os.name == "nt" else "bin/python")


def _build_devkit_venv() -> tuple[Path | None, str]:
    """Create the devkit venv (atomically: build beside it, then rename); (python, why-not)."""
    if MARKER.is_file() and json.loads(MARKER.read_text()).get("spec") == DEVKIT_SPEC:
        return _venv_python(DEVKIT_VENV), ""
    partial = REPO / f".venv-devkit.partial{os.getpid()}"
    shutil.rmtree(partial, ignore_errors=True)
    t0 = time.perf_counter()
    try:
        subprocess.run([sys.executable, "-m", "venv", str(partial)], check=True, capture_output=True, timeout=300)
        py = _venv_python(partial)
        proc = subprocess.run(
            [str(py), "-m", "pip", "install", "-q", "--disable-pip-version-check", "--no-compile", DEVKIT_SPEC],
            capture_output=True, text=True, timeout=1200,
        )  # fmt: skip
        if proc.returncode:
            tail = " ".join((proc.stderr or proc.stdout).strip().splitlines()[-3:])
            return None, f"pip install {DEVKIT_SPEC} failed: {tail}"
        check = subprocess.run(
            [str(py), "-c", "import nuscenes.eval.lidarseg.evaluate"], capture_output=True, text=True
        )
        if check.returncode:
            return None, f"the devkit does not import: {check.stderr.strip().splitlines()[-1:]}"
        (partial / MARKER.name).write_text(json.dumps({"spec": DEVKIT_SPEC, "seconds": time.perf_counter() - t0}))
        shutil.rmtree(DEVKIT_VENV, ignore_errors=True)
        try:
            os.replace(partial, DEVKIT_VENV)
        except OSError:  # another session finished first: use its venv
            if not MARKER.is_file():
                raise
        return _venv_python(DEVKIT_VENV), ""
    except (OSError, subprocess.SubprocessError) as exc:
        return None, f"cannot build the devkit venv: {exc}"
    finally:
        shutil.rmtree(partial, ignore_errors=True)


@pytest.fixture(scope="session")
def devkit_python() -> Path:
    """The interpreter of the nuscenes-devkit venv (built when absent)."""
    from nusc_helpers import devkit_unavailable

    python, why = _build_devkit_venv()
    if python is None:
        devkit_unavailable(why)
    return python


@pytest.fixture(scope="session")
def referee(devkit_python: Path) -> Callable[[dict[str, Any]], dict[str, Any]]:
    """``referee(request) -> answer``: one question to the devkit (see referee.py)."""

    def ask(request: dict[str, Any]) -> dict[str, Any]:
        env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
        proc = subprocess.run(
            [str(devkit_python), str(REFEREE)], input=json.dumps(request), capture_output=True, text=True,
            timeout=300, env=env, cwd=REFEREE.parent,
        )  # fmt: skip
        assert proc.returncode == 0, f"referee failed: {proc.stderr[-2000:]}"
        return json.loads(proc.stdout)

    return ask


@pytest.fixture
def kitti_root() -> Path:
    """The real SemanticKITTI sample of the repository (sequence 00, three scans); tests must not change it."""
    return require_test_data(KITTI / "sequences" / "00" / "velodyne").parents[2].resolve()


@pytest.fixture
def nusc_sample() -> Path:
    """The real nuScenes sample of the repository (one LIDAR_TOP scan and its labels)."""
    from nusc_helpers import NUSC_SAMPLE

    return require_test_data(NUSC_SAMPLE / "samples" / "LIDAR_TOP").parents[1].resolve()
