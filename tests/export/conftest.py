"""A fresh virtual environment WITHOUT torch: numpy, onnxruntime, the toolbox's core dependencies except
torch, and the toolbox's wheel (``lidarseg_wheel`` of tests/conftest.py: built from this checkout with
``--no-deps --no-build-isolation``, installed ``--no-deps``). One per session; ``lidarseg infer -c FILE.onnx``
must run there."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import tomllib

REPO = Path(__file__).resolve().parents[2]


def _requirements() -> list[str]:
    """The toolbox's dependencies less torch, plus onnxruntime (from its ``onnx`` extra), read from pyproject.toml."""
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    core = [d for d in project["dependencies"] if not d.replace(" ", "").lower().startswith("torch")]
    return core + [d for d in project["optional-dependencies"]["onnx"] if d.startswith("onnxruntime")]


def _ok(*args: str | Path, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run([str(a) for a in args], capture_output=True, text=True, timeout=600, env=env)
    if proc.returncode != 0:
        pytest.fail(f"{args} exited {proc.returncode}\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    return proc


@pytest.fixture(scope="session")
def torchless_venv(tmp_path_factory: pytest.TempPathFactory, lidarseg_wheel: Path) -> Path:
    """The venv's ``bin`` folder (its ``python`` and ``lidarseg``)."""
    base = tmp_path_factory.mktemp("torchless")
    root = base / "venv"
    # --without-pip: nothing runs pip inside this venv; this interpreter's pip installs into it (``--python``),
    # which saves the seconds of ensurepip
    _ok(sys.executable, "-m", "venv", "--without-pip", root)
    python = root / "bin" / "python"
    env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "PYTHONPATH")}
    env.update(PIP_NO_INPUT="1", PIP_DISABLE_PIP_VERSION_CHECK="1")
    pip = (sys.executable, "-m", "pip", "--python", python, "install", "-q", "--no-compile")
    # --no-compile: one process runs in this venv; it compiles only the modules it imports
    _ok(*pip, *_requirements(), env=env)
    _ok(*pip, "--no-deps", lidarseg_wheel, env=env)  # tests/conftest.py
    probe = subprocess.run([python, "-c", "import torch"], capture_output=True, text=True)
    assert probe.returncode != 0, "the torch-free venv must not have torch"
    return root / "bin"
