"""Preset schema, loader, overrides, provenance, and presets from an installed wheel."""

from __future__ import annotations

import json
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
from helpers import REPO_ROOT

from lidarseg_cli.cli.app import main
from lidarseg_cli.config.presets import flatten, parse_override, resolve
from lidarseg_cli.config.schema import RunConfig
from lidarseg_cli.errors import ConfigError, ExitCode
from lidarseg_cli.plugins import PluginRegistry

MINKUNET_PRESETS = [f"minkunet-{v}" for v in ("18-w16", "18-w20", "18-w32", "34-w32", "50-w32", "101-w32")]


def test_lists_the_six_minkunet_presets(capsys) -> None:
    assert main(["presets", "list", "--json"]) == ExitCode.OK
    presets = {p["name"]: p for p in json.loads(capsys.readouterr().out)["presets"]}
    assert set(MINKUNET_PRESETS) <= set(presets)
    assert all(presets[n]["source"] == "builtin" and presets[n]["description"] for n in MINKUNET_PRESETS)


@pytest.mark.parametrize("name", MINKUNET_PRESETS)
def test_every_builtin_preset_resolves(name: str) -> None:
    result = resolve(name)
    assert result.config.model.family == "minkunet"
    assert result.config.model.variant == name.removeprefix("minkunet-")


def test_resolved_config_is_complete_with_sources(capsys) -> None:
    assert main(["presets", "show", "minkunet-34-w32", "--resolved", "--json", "--set", "train.lr=0.002"]) == 0
    doc = json.loads(capsys.readouterr().out)
    complete = flatten(RunConfig().model_dump(mode="json"))
    assert set(flatten(doc["config"])) == set(complete), "every schema field is present"
    assert set(doc["provenance"]) == set(complete)
    assert doc["config"]["model"]["variant"] == "34-w32"
    assert doc["provenance"]["model.variant"] == "preset:minkunet-34-w32"
    assert doc["config"]["train"]["lr"] == 0.002 and doc["provenance"]["train.lr"] == "override"
    assert doc["provenance"]["train.weight_decay"] == "default"
    assert doc["config"]["train"]["optimizer"] == "adamw" and doc["config"]["train"]["schedule"] == "onecycle"


def test_raw_show_prints_the_file(capsys) -> None:
    assert main(["presets", "show", "minkunet-18-w16"]) == 0
    assert 'variant = "18-w16"' in capsys.readouterr().out


@pytest.mark.parametrize(
    ("body", "message"),
    [
        ('[model]\nfamily = "minkunet"\nvarian = "18-w16"\n', "model.varian: unknown key"),
        ('[train]\nbatch_size = "two"\n', "train.batch_size: Input should be a valid integer"),
        ("[train]\nlr = -0.1\n", "train.lr: Input should be greater than 0"),
        ("[train]\nepochs = 0\n", "train.epochs: Input should be greater than or equal to 1"),
        ('[dataset]\nlabels = "boxes"\n', "dataset.labels: Input should be 'labels' or 'scribbles'"),
        ("learning_rate = 3\n", "learning_rate: unknown key"),
        ('[[augmentations]]\nname = "jitter"\np = 1.5\n', "augmentations.0.p: Input should be less than or equal to 1"),
        ('[model]\nfamily = "no-such-family"\n', "model.family: no model named 'no-such-family' is installed"),
        ("[train\nlr = 1\n", "is not valid TOML"),
    ],
)
def test_invalid_preset_file_exits_3_with_the_field_path(tmp_path: Path, body: str, message: str, capsys) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(body)
    assert main(["presets", "show", str(path), "--resolved"]) == ExitCode.CONFIG
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1, err


def test_preset_from_a_path(tmp_path: Path) -> None:
    path = tmp_path / "mine.toml"
    path.write_text('[model]\nvariant = "18-w32"\n[train]\nepochs = 3\n')
    result = resolve(str(path))
    assert result.config.model.variant == "18-w32" and result.config.train.epochs == 3
    assert result.provenance["train.epochs"] == "preset:mine"


@pytest.mark.parametrize(
    ("text", "path", "value"),
    [
        ("train.lr=0.002", ["train", "lr"], 0.002),
        ("train.amp=true", ["train", "amp"], True),
        ("train.betas=[0.8, 0.9]", ["train", "betas"], [0.8, 0.9]),
        ("model.variant=34-w32", ["model", "variant"], "34-w32"),
        ("dataset.root=/data/kitti", ["dataset", "root"], "/data/kitti"),
        ('description="a b"', ["description"], "a b"),
    ],
)
def test_override_parsing(text: str, path: list[str], value: object) -> None:
    assert parse_override(text) == (path, value)


@pytest.mark.parametrize("text", ["train.lr", "=3", "train..lr=1"])
def test_malformed_override(text: str) -> None:
    with pytest.raises(ConfigError, match=r"section\.key=value"):
        parse_override(text)


def test_override_is_validated_like_the_file() -> None:
    with pytest.raises(ConfigError, match=r"train\.batch_size: Input should be greater than or equal to 1"):
        resolve("minkunet-18-w16", ["train.batch_size=0"])
    with pytest.raises(ConfigError, match="is not a section"):
        resolve("minkunet-18-w16", ["train.epochs.x=1"])


def test_presets_work_from_an_installed_wheel(tmp_path: Path) -> None:
    """Build the wheel, unpack it as pip would, and list presets from a directory outside the checkout."""
    wheels = tmp_path / "wheels"
    build = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(wheels),
            str(REPO_ROOT),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert build.returncode == 0, build.stderr
    (wheel,) = wheels.glob("lidarseg-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert "lidarseg_cli/presets/minkunet-34-w32.toml" in names
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    code = (
        "import json, lidarseg_cli; from lidarseg_cli.config.presets import list_presets, builtin_preset_dir;"
        "print(json.dumps([lidarseg_cli.__file__, str(builtin_preset_dir()), [p.name for p in list_presets()]]))"
    )
    run = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        cwd=elsewhere,
        env={"PYTHONPATH": str(site), "PATH": "/usr/bin:/bin"},
        timeout=120,
    )
    assert run.returncode == 0, run.stderr
    module_file, preset_dir, names_found = json.loads(run.stdout)
    assert module_file.startswith(str(site)) and preset_dir.startswith(str(site))
    assert set(MINKUNET_PRESETS) <= set(names_found)


def test_every_shipped_preset_resolves_against_the_installed_plugins() -> None:
    from lidarseg_cli.config.presets import list_presets

    builtin = [p.name for p in list_presets() if p.source == "builtin"]
    assert len(builtin) > 30
    registry = PluginRegistry()  # the installed plugins, discovered once (a new registry per preset re-reads them all)
    for name in builtin:
        result = resolve(name, registry=registry)  # validates and checks every plugin name
        assert result.config.description, f"preset {name} has no description"
