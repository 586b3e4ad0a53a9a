"""Entry-point discovery: built-ins, the example plugin, broken and incompatible plugins, name clashes."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
from helpers import make_fake_distribution, run_cli

from lidarseg_cli.cli.app import main
from lidarseg_cli.errors import ConfigError, ExitCode, PluginError
from lidarseg_cli.plugins import PluginRegistry

BUILTINS = {
    ("lidarseg.models", "minkunet"),
    ("lidarseg.backends", "native"),
    ("lidarseg.datasets", "semantickitti"),
    ("lidarseg.datasets", "synthetic"),
}
EXAMPLE = {
    ("lidarseg.models", "pointmlp"),
    ("lidarseg.augmentations", "jitter"),
    ("lidarseg.presets", "example"),
    ("lidarseg.commands", "example-info"),
}


def _listing(capsys: pytest.CaptureFixture[str], *args: str) -> list[dict]:
    assert main(["plugins", "list", "--json", *args]) == ExitCode.OK
    return json.loads(capsys.readouterr().out)["plugins"]


def test_lists_builtins_and_the_installed_example_plugin(capsys) -> None:
    plugins = _listing(capsys)
    found = {(p["group"], p["name"]): p for p in plugins}
    assert set(found) >= BUILTINS, "built-ins register through the entry-point groups"
    assert set(found) >= EXAMPLE, "install it: pip install -e plugins/lidarseg-example (the README test command)"
    for key in BUILTINS:
        assert found[key]["distribution"] == "lidarseg" and found[key]["builtin"]
    for key in EXAMPLE:
        assert found[key]["distribution"] == "lidarseg-example" and not found[key]["builtin"]
        assert found[key]["status"] == "installed"  # metadata only, nothing imported


def test_check_imports_every_plugin(capsys) -> None:
    plugins = _listing(capsys, "--check")
    status = {(p["group"], p["name"]): p["status"] for p in plugins}
    for key in BUILTINS | EXAMPLE:
        assert status[key] == "ok", (key, [p for p in plugins if (p["group"], p["name"]) == key])


def test_group_filter(capsys) -> None:
    plugins = _listing(capsys, "--group", "models")
    assert {p["group"] for p in plugins} == {"lidarseg.models"}
    assert main(["plugins", "list", "--group", "nonsense"]) == ExitCode.CONFIG


def test_example_plugin_is_used_through_the_cli(capsys) -> None:
    assert main(["presets", "show", "example-pointmlp", "--resolved", "--json"]) == ExitCode.OK
    doc = json.loads(capsys.readouterr().out)
    assert doc["config"]["model"]["family"] == "pointmlp"
    assert doc["provenance"]["model.family"] == "preset:example-pointmlp"
    registry = PluginRegistry()
    family = registry.load("models", "pointmlp")
    model = family.create("tiny", num_classes=19)
    assert sum(p.numel() for p in model.parameters()) > 0


def test_discovery_reads_metadata_only(fake_site: Path) -> None:
    (fake_site / "lidarseg_lazy_probe.py").write_text("raise RuntimeError('imported too early')\n")
    make_fake_distribution(fake_site, "lidarseg-lazy", "1.0", {"lidarseg.models": {"lazy": "lidarseg_lazy_probe:x"}})
    registry = PluginRegistry(strict=False, warn=False)
    assert "lazy" in registry.names("models")
    assert "lidarseg_lazy_probe" not in sys.modules


def test_broken_plugin_is_isolated(fake_site: Path, capsys) -> None:
    make_fake_distribution(
        fake_site,
        "lidarseg-broken",
        "0.3",
        {"lidarseg.models": {"broken": "no_such_module_abc:family"}, "lidarseg.presets": {"bad": "no_such_module_abc"}},
    )
    # Other commands keep working; one warning on stderr.
    assert main(["presets", "list", "--json"]) == ExitCode.OK
    captured = capsys.readouterr()
    assert {p["name"] for p in json.loads(captured.out)["presets"]} >= {"minkunet-18-w16"}
    assert captured.err.count("warning: plugin 'bad'") == 1
    assert main(["presets", "show", "minkunet-34-w32", "--resolved", "--json"]) == ExitCode.OK
    capsys.readouterr()
    # --check lists it as failed with its error, and the rest as ok.
    plugins = {(p["group"], p["name"]): p for p in _listing(capsys, "--check")}
    broken = plugins[("lidarseg.models", "broken")]
    assert broken["status"] == "failed" and "no_such_module_abc" in broken["error"]
    assert broken["distribution"] == "lidarseg-broken"
    assert plugins[("lidarseg.models", "minkunet")]["status"] == "ok"
    # Using it directly is a plugin error with the distribution named.
    with pytest.raises(PluginError, match="lidarseg-broken"):
        PluginRegistry(warn=False).load("models", "broken")


def test_strict_mode_turns_failures_into_exit_6(fake_site: Path, monkeypatch, capsys) -> None:
    make_fake_distribution(fake_site, "lidarseg-broken", "0.3", {"lidarseg.models": {"broken": "no_such_mod_q:family"}})
    monkeypatch.setenv("LIDARSEG_STRICT_PLUGINS", "1")
    assert main(["plugins", "list"]) == ExitCode.OK  # metadata only: nothing failed yet
    capsys.readouterr()
    assert main(["plugins", "list", "--check", "--json"]) == ExitCode.PLUGIN
    captured = capsys.readouterr()
    assert json.loads(captured.out)["schema"] == "lidarseg.plugins/1"
    assert "no_such_mod_q" in captured.err and captured.err.count("\n") == 1


def test_incompatible_api_version(fake_site: Path) -> None:
    (fake_site / "lidarseg_future.py").write_text("class family:\n    api_version = 99\n")
    make_fake_distribution(
        fake_site, "lidarseg-future", "9.0", {"lidarseg.models": {"future": "lidarseg_future:family"}}
    )
    registry = PluginRegistry(strict=False, warn=False)
    with pytest.raises(PluginError, match="needs plugin API 99"):
        registry.load("models", "future")
    assert registry.record("models", "future").status == "incompatible"


def test_name_clash_builtin_wins_and_both_are_named(fake_site: Path, capsys) -> None:
    (fake_site / "lidarseg_clash.py").write_text("family = 'impostor'\n")
    make_fake_distribution(
        fake_site, "lidarseg-clash", "1.0", {"lidarseg.models": {"minkunet": "lidarseg_clash:family"}}
    )
    registry = PluginRegistry(strict=False, warn=False)
    assert registry.record("models", "minkunet").distribution == "lidarseg"
    plugins = _listing(capsys, "--group", "models")
    clashing = [p for p in plugins if p["name"] == "minkunet"]
    assert {p["distribution"] for p in clashing} == {"lidarseg", "lidarseg-clash"}
    loser = next(p for p in clashing if p["distribution"] == "lidarseg-clash")
    assert loser["status"] == "shadowed"
    assert "lidarseg-clash" in loser["error"] and "lidarseg wins" in loser["error"]
    assert registry.load("models", "minkunet") != "impostor"


def test_clash_between_third_parties_is_deterministic(fake_site: Path) -> None:
    (fake_site / "lidarseg_twin.py").write_text("a = 'from a'\nb = 'from b'\n")
    make_fake_distribution(fake_site, "zeta-plugin", "1.0", {"lidarseg.augmentations": {"twin": "lidarseg_twin:b"}})
    make_fake_distribution(fake_site, "alpha-plugin", "1.0", {"lidarseg.augmentations": {"twin": "lidarseg_twin:a"}})
    registry = PluginRegistry(strict=False, warn=False)
    assert registry.load("augmentations", "twin") == "from a"


def test_unknown_name_lists_what_is_installed() -> None:
    with pytest.raises(ConfigError, match=r"installed: .*minkunet"):
        PluginRegistry().record("models", "no-such-model")


def test_broken_plugin_in_a_fresh_process(tmp_path: Path) -> None:
    site = tmp_path / "site"
    make_fake_distribution(site, "lidarseg-broken", "0.3", {"lidarseg.presets": {"bad": "no_such_module_z"}})
    env = {"PYTHONPATH": str(site)}
    ok = run_cli("presets", "list", "--json", env=env)
    assert ok.returncode == 0 and "no_such_module_z" in ok.stderr
    strict = run_cli("presets", "list", env={**env, "LIDARSEG_STRICT_PLUGINS": "1"})
    assert strict.returncode == ExitCode.PLUGIN
    assert "Traceback" not in strict.stderr
