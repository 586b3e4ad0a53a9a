"""docs/reproduce.md stays true: every command names a preset that exists, with options that exist."""

from __future__ import annotations

import re
import shlex

import pytest
import typer.main
from helpers import REPO_ROOT

from lidarseg_cli.cli.app import app
from lidarseg_cli.config.presets import list_presets

DOC = (REPO_ROOT / "docs" / "reproduce.md").read_text(encoding="utf-8")
FENCED = re.findall(r"```bash\n(.*?)```", DOC, flags=re.S)
BLOCKS = [line for block in FENCED for line in block.replace("\\\n", "").splitlines()]
COMMANDS = [shlex.split(c) for c in re.findall(r"`(lidarseg [^`]+)`", DOC)]
COMMANDS += [shlex.split(line) for line in BLOCKS if line.startswith("lidarseg ")]
COMMANDS = [c for c in COMMANDS if len(c) > 2]  # not the bare command names of the prose
PRESETS = {p.name: p for p in list_presets()}


def _options(name: str) -> set[str]:
    sub = typer.main.get_command(app).commands[name]  # type: ignore[attr-defined]
    return {opt for param in sub.params for opt in (*param.opts, *param.secondary_opts)}


def test_the_doc_has_the_commands_of_every_table() -> None:
    for heading in ("Table 1", "Table 2", "Table 3", "Table 4", "Table 5", "Figure 4", "Table 6", "Table 7"):
        assert f"## {heading} " in DOC
    assert sum(c[1] == "train" for c in COMMANDS) >= 240
    assert sum(c[1] == "eval" for c in COMMANDS) >= 270


@pytest.mark.parametrize("sub", ["train", "eval", "bench-backend"])
def test_every_option_exists(sub: str) -> None:
    known = _options(sub)
    used = {tok.split("=")[0] for c in COMMANDS if c[1] == sub for tok in c[2:] if tok.startswith("-")}
    assert used and used <= known, used - known


def test_every_preset_exists_and_every_checkpoint_is_trained() -> None:
    trained: set[str] = set()
    for c in COMMANDS:
        for flag in ("--preset", "--model"):
            if flag in c:
                name = c[c.index(flag) + 1]
                assert name in PRESETS, f"{shlex.join(c)}: no preset {name!r}"
        if c[1] == "train":
            work = c[c.index("-w") + 1] if "-w" in c else f"work_dirs/{c[c.index('--preset') + 1]}"
            trained.add(work)
    for c in COMMANDS:
        if c[1] == "eval":
            checkpoint = c[c.index("--checkpoint") + 1]
            assert checkpoint.endswith("/best.pt") and checkpoint.removesuffix("/best.pt") in trained, checkpoint


def test_every_preset_with_a_report_row_is_in_the_doc() -> None:
    named = {c[c.index("--preset") + 1] for c in COMMANDS if "--preset" in c}
    missing = sorted(name for name, info in PRESETS.items() if info.reproduces and name not in named)
    assert not missing
