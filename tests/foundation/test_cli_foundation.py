"""The root command: subcommands, exit codes, one-line errors, JSON output and a torch-free start."""

from __future__ import annotations

import json
import re

import pytest
from helpers import run_cli

from lidarseg_cli.cli.app import main
from lidarseg_cli.errors import ExitCode

SUBCOMMANDS = ("prepare", "train", "eval", "bench-backend", "profile", "infer", "plugins", "presets")


def test_help_lists_the_eight_subcommands_and_the_exit_codes() -> None:
    result = run_cli("--help", env={"COLUMNS": "200"})
    assert result.returncode == 0, result.stderr
    listed = set(re.findall(r"^│ ([a-z-]+)\s", result.stdout, flags=re.M))
    assert set(SUBCOMMANDS) <= listed
    for code in ("0 ok", "2 usage", "3 invalid preset", "4 data", "5 backend", "6 plugin", "130 interrupted"):
        assert code in result.stdout


@pytest.mark.parametrize("args", [("--help",), ("plugins", "list"), ("plugins", "list", "--json")])
def test_fast_start_does_not_import_torch(args: tuple[str, ...]) -> None:
    result = run_cli(*args, python_flags=("-X", "importtime"))
    assert result.returncode == 0, result.stderr
    imported = {line.split("|")[-1].strip() for line in result.stderr.splitlines() if line.startswith("import time:")}
    assert "lidarseg_cli.cli.app" in imported
    assert not {m for m in imported if m == "torch" or m.startswith("torch.")}, "torch imported at start-up"
    assert "numpy" not in imported


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--version"]) == ExitCode.OK
    assert capsys.readouterr().out.startswith("lidarseg ")


def test_usage_error_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["train"]) == ExitCode.USAGE  # --preset is required
    assert main(["presets", "list", "--no-such-option"]) == ExitCode.USAGE
    assert "No such option" in capsys.readouterr().err


def test_invalid_preset_exits_3_with_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["presets", "show", "minkunet-18-w16", "--set", "train.lr=0"]) == ExitCode.CONFIG
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert "train.lr: Input should be greater than 0" in err


def test_strict_plugin_failure_exits_6(fake_site, monkeypatch: pytest.MonkeyPatch, capsys) -> None:
    from helpers import make_fake_distribution

    make_fake_distribution(fake_site, "lidarseg-broken", "0.1", {"lidarseg.presets": {"broken": "no_such_module_xyz"}})
    monkeypatch.setenv("LIDARSEG_STRICT_PLUGINS", "1")
    assert main(["presets", "list"]) == ExitCode.PLUGIN
    assert "no_such_module_xyz" in capsys.readouterr().err


def test_interrupt_exits_130(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    import lidarseg_cli.cli.presets_cmd as presets_cmd

    def interrupted(*_a: object, **_k: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(presets_cmd, "list_presets", interrupted)
    assert main(["presets", "list"]) == ExitCode.INTERRUPTED
    assert "interrupted" in capsys.readouterr().err


def test_debug_shows_the_traceback(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--debug", "presets", "show", "no-such-preset"]) == ExitCode.CONFIG
    err = capsys.readouterr().err
    assert "Traceback" in err and "unknown preset 'no-such-preset'" in err
    assert main(["presets", "show", "no-such-preset"]) == ExitCode.CONFIG
    assert "Traceback" not in capsys.readouterr().err


@pytest.mark.parametrize(
    ("args", "schema"),
    [
        (["plugins", "list", "--json"], "lidarseg.plugins/1"),
        (["presets", "list", "--json"], "lidarseg.presets/1"),
        (["presets", "show", "minkunet-18-w16", "--json"], "lidarseg.preset/1"),
        (["presets", "show", "minkunet-18-w16", "--resolved", "--json"], "lidarseg.preset/1"),
    ],
)
def test_json_output_is_one_document_with_a_schema(args: list[str], schema: str, capsys) -> None:
    assert main(args) == ExitCode.OK
    document = json.loads(capsys.readouterr().out)  # fails on anything but exactly one document
    assert document["schema"] == schema


def test_python_dash_m_runs_the_same_cli() -> None:
    result = run_cli("presets", "list", "--json")
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout)["schema"] == "lidarseg.presets/1"
