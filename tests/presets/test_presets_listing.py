"""`presets list` shows the report rows a preset reproduces and filters by them (`--reproduces`)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from lidarseg_cli.cli.app import main
from lidarseg_cli.config.presets import list_presets, resolve
from lidarseg_cli.errors import ConfigError, ExitCode


def _listed(capsys: pytest.CaptureFixture[str], *args: str) -> dict[str, dict[str, object]]:
    assert main(["presets", "list", "--json", *args]) == ExitCode.OK
    doc = json.loads(capsys.readouterr().out)
    assert doc["schema"] == "lidarseg.presets/1"
    return {p["name"]: p for p in doc["presets"]}


def test_json_lists_the_rows_of_every_preset(capsys: pytest.CaptureFixture[str]) -> None:
    presets = _listed(capsys)
    assert all(isinstance(p["reproduces"], list) for p in presets.values())
    assert "Table 2: MinkUNet +Mix, SemanticKITTI" in presets["minkunet-34-w32-mix"]["reproduces"]
    assert presets["quickstart"]["reproduces"] == []


def test_filter_is_a_case_insensitive_substring(capsys: pytest.CaptureFixture[str]) -> None:
    assert set(_listed(capsys, "--reproduces", "table 7")) == {"minkunet-34-w32-mix", "cylinder3d-mix", "frnet-mix"}
    main_rows = _listed(capsys, "--reproduces", "Table 2").keys()
    nuscenes = _listed(capsys, "--reproduces", "NUSCENES").keys()
    assert len(main_rows & nuscenes) == 10  # five models, base and +Mix (CENet has no nuScenes row)
    assert _listed(capsys, "--reproduces", "no such table") == {}


def test_every_table_of_the_report_has_presets() -> None:
    counts = {t: len(list_presets(reproduces=f"Table {t}:")) for t in range(2, 8)}
    # Table 3: 16 backbone x method rows x 4 labelled fractions x 3 data sets
    assert counts == {2: 22, 3: 192, 4: 10, 5: 6, 6: 12, 7: 3}


def test_human_listing_shows_the_rows(capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("COLUMNS", "250")  # one line per row
    assert main(["presets", "list", "--reproduces", "Table 5"]) == ExitCode.OK
    out = capsys.readouterr().out
    assert "minkunet-101-w32" in out and "Table 5: MinkUNet-101-W32" in out
    assert "cylinder3d" not in out


def test_reproduces_must_be_a_list_of_strings(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "bad.toml"
    path.write_text('reproduces = "Table 2"\n')
    assert main(["presets", "show", str(path), "--resolved"]) == ExitCode.CONFIG
    assert "reproduces: Input should be a valid list" in capsys.readouterr().err
    path.write_text('reproduces = ["Table 6: mine"]\n')
    assert resolve(str(path)).config.reproduces == ["Table 6: mine"]


def test_unknown_preset_suggests_close_names() -> None:
    with pytest.raises(ConfigError) as info:
        resolve("minkunet-34-w3")
    assert "unknown preset 'minkunet-34-w3'" in str(info.value) and "minkunet-34-w32" in (info.value.hint or "")
