"""``keep_freed_memory``: large blocks come from glibc's heap and stay there, in a fresh process each."""

from __future__ import annotations

import os
import platform
import subprocess
import sys

import pytest

pytestmark = pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="the policy only acts on glibc")

PROBE = """
import ctypes, resource, sys
from lidarseg_cli.engine.allocator import keep_freed_memory, return_freed_memory
policy = keep_freed_memory() if sys.argv[1].startswith("apply") else "untouched"
libc = ctypes.CDLL(None)
libc.malloc.restype = ctypes.c_void_p
libc.free.argtypes = [ctypes.c_void_p]
def touch_and_free():  # what a tensor's storage does (numpy would ask for huge pages instead)
    block = libc.malloc(64 << 20)  # 64 MiB, far above glibc's largest mmap threshold
    ctypes.memset(block, 1, 64 << 20)
    libc.free(block)
def faults():
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt
touch_and_free()
if sys.argv[1] == "apply-then-trim":
    return_freed_memory()
before = faults()
touch_and_free()  # the same size again
print(policy, faults() - before)
"""


def probe(mode: str, **env: str) -> tuple[str, int]:
    """The policy and the page faults of a second 64 MiB allocation, in a fresh interpreter."""
    base = {k: v for k, v in os.environ.items() if k not in ("LIDARSEG_MALLOC", "GLIBC_TUNABLES")}
    proc = subprocess.run(
        [sys.executable, "-c", PROBE, mode], capture_output=True, text=True, timeout=60, env={**base, **env}
    )
    assert proc.returncode == 0, proc.stderr
    policy, faults = proc.stdout.split()
    return policy, int(faults)


PAGES = (64 << 20) // 4096  # 16,384 pages of 4 KiB


def test_freed_blocks_are_reused_without_page_faults() -> None:
    policy, faults = probe("apply")
    assert policy == "keep-freed" and faults < PAGES // 8
    assert probe("none")[1] > PAGES // 2  # glibc's default: mmap'd, unmapped on free, faulted in again


@pytest.mark.parametrize(
    "env", [{"LIDARSEG_MALLOC": "system"}, {"GLIBC_TUNABLES": "glibc.malloc.arena_max=2"}], ids=["opt-out", "tunables"]
)
def test_the_users_choice_is_left_alone(env: dict[str, str]) -> None:
    policy, faults = probe("apply", **env)
    assert policy == "system" and faults > PAGES // 2


def test_the_executable_applies_it_before_running_the_command(monkeypatch: pytest.MonkeyPatch) -> None:
    from lidarseg_cli.cli import app

    calls: list[str] = []
    monkeypatch.setattr(app.allocator, "keep_freed_memory", lambda: calls.append("applied") or "keep-freed")
    monkeypatch.setattr(app, "main", lambda argv=None: calls.append("main") or 0)
    with pytest.raises(SystemExit) as exit_info:
        app.run()
    assert exit_info.value.code == 0 and calls == ["applied", "main"]


def test_returning_freed_memory_hands_it_back_whatever_the_policy() -> None:
    """What ``bench-backend`` does before measuring a peak: the next large block is faulted in again."""
    policy, faults = probe("apply-then-trim")
    assert policy == "keep-freed" and faults > PAGES // 2
