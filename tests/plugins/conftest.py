"""A fresh virtual environment with lidarseg installed from its wheel, shared by the plugin-wheel tests.

One venv per test session (``fresh_venv``): ``python -m venv``, then ``torch==2.13.0`` (pinned and
installed first, so that pip takes the local CPU build and never resolves a plain ``torch``), then
the toolbox's wheel (built from this checkout once per session, ``lidarseg_wheel`` of tests/conftest.py)
with its dependencies, ``pytest`` and ``hatchling`` (the plugins are built without build isolation, so
nothing is fetched per build). Everything runs
as subprocesses of that venv: nothing of the development environment leaks in.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

TORCH = "torch==2.13.0"
"""The torch release the venv gets; pinned so that pip uses the local build."""


def _output(proc: subprocess.CompletedProcess[str]) -> str:
    return f"--- stdout ---\n{proc.stdout[-6000:]}\n--- stderr ---\n{proc.stderr[-6000:]}"


@dataclass(frozen=True)
class FreshVenv:
    """A virtual environment with lidarseg installed from its wheel; runs its executables."""

    root: Path
    wheels: Path
    """Where the built wheels go."""
    home: Path
    """Scratch folder for caches and data roots (the subprocesses' ``LIDARSEG_*`` and ``XDG_*`` folders)."""

    @property
    def bin(self) -> Path:
        return self.root / ("Scripts" if os.name == "nt" else "bin")

    @property
    def python(self) -> Path:
        return self.bin / ("python.exe" if os.name == "nt" else "python")

    def env(self) -> dict[str, str]:
        """The environment of the venv's processes: its bin first, no trace of the calling venv."""
        # PYTHONDONTWRITEBYTECODE goes too: the packages are installed --no-compile (see fresh_venv), so the
        # venv's interpreters write the bytecode of what they import, once
        drop = ("VIRTUAL_ENV", "PYTHONPATH", "PYTHONHOME", "PYTHONDONTWRITEBYTECODE")
        env = {k: v for k, v in os.environ.items() if k not in drop}
        env.update(
            PATH=f"{self.bin}{os.pathsep}{env.get('PATH', '')}",
            OMP_NUM_THREADS="1",
            PIP_NO_INPUT="1",
            PIP_DISABLE_PIP_VERSION_CHECK="1",
            LIDARSEG_CACHE_DIR=str(self.home / "cache"),
            LIDARSEG_DATA=str(self.home / "data"),
            XDG_CACHE_HOME=str(self.home / "xdg-cache"),
            XDG_DATA_HOME=str(self.home / "xdg-data"),
            NO_COLOR="1",
            COLUMNS="200",
        )
        return env

    def run(
        self, program: str, *args: str | Path, cwd: Path | None = None, timeout: float = 600
    ) -> subprocess.CompletedProcess[str]:
        """Run the venv's ``program`` (``lidarseg``, ``pytest``, ``python``, ...), whatever its exit code."""
        return subprocess.run(
            [str(self.bin / program), *(str(a) for a in args)],
            capture_output=True,
            text=True,
            cwd=cwd or self.home,
            env=self.env(),
            timeout=timeout,
        )

    def ok(self, program: str, *args: str | Path, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
        """Run ``program``; a non-zero exit fails the test with the command's output."""
        proc = self.run(program, *args, cwd=cwd)
        if proc.returncode != 0:
            command = " ".join([program, *(str(a) for a in args)])
            pytest.fail(f"`{command}` exited {proc.returncode}\n{_output(proc)}", pytrace=False)
        return proc

    def pip(self, *args: str | Path) -> subprocess.CompletedProcess[str]:
        """``python -m pip ARGS`` in the venv; a failure fails the test with pip's output."""
        return self.ok("python", "-m", "pip", *args)

    def build_wheel(self, project: Path) -> Path:
        """Build the wheel of the project folder ``project`` into :attr:`wheels`; its path."""
        before = set(self.wheels.glob("*.whl"))
        self.pip("wheel", "--no-deps", "--no-build-isolation", "-w", self.wheels, project)
        built = sorted(set(self.wheels.glob("*.whl")) - before)
        assert len(built) == 1, f"expected one new wheel from {project}, found {built}"
        return built[0]

    def lidarseg_json(self, *args: str | Path, cwd: Path | None = None) -> dict[str, Any]:
        """``lidarseg ARGS --json`` in the venv, which must succeed; its JSON document."""
        proc = self.ok("lidarseg", *args, "--json", cwd=cwd)
        try:
            return json.loads(proc.stdout)
        except json.JSONDecodeError:
            pytest.fail(f"`lidarseg {' '.join(map(str, args))} --json` printed no JSON\n{_output(proc)}", pytrace=False)

    def plugins(self, group: str) -> dict[str, dict[str, Any]]:
        """``lidarseg plugins list --check --group GROUP``: name -> record (the active ones and the shadowed)."""
        doc = self.lidarseg_json("plugins", "list", "--check", "--group", group)
        return {p["name"]: p for p in doc["plugins"]}


@pytest.fixture(scope="session")
def fresh_venv(tmp_path_factory: pytest.TempPathFactory, lidarseg_wheel: Path) -> FreshVenv:
    """A new venv with lidarseg installed from the wheel of this checkout (built once per session)."""
    base = tmp_path_factory.mktemp("fresh-venv")
    venv = FreshVenv(root=base / "venv", wheels=base / "wheels", home=base / "home")
    venv.wheels.mkdir()
    venv.home.mkdir()
    made = subprocess.run([sys.executable, "-m", "venv", str(venv.root)], capture_output=True, text=True, timeout=300)
    if made.returncode != 0 or not venv.python.exists():
        pytest.skip(
            f"`{sys.executable} -m venv` is unavailable here (exit {made.returncode}: "
            f"{(made.stderr or made.stdout).strip().splitlines()[-1:] or 'no output'}); on Debian/Ubuntu "
            "install python3-venv"
        )
    # --no-compile: byte-compiling all of torch at install time costs more than compiling what the tests import
    venv.pip("install", "--no-compile", TORCH)  # first and pinned: the local CPU build, never a resolved plain `torch`
    venv.pip("install", "--no-compile", "hatchling>=1.24", "pytest>=8", lidarseg_wheel)  # wheel: tests/conftest.py
    return venv
