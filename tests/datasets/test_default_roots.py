"""Default data roots (``--root`` → ``dataset.root`` → ``$LIDARSEG_DATA/<name>`` → ``./data/<name>``) and
``prepare --split`` without ``--sequences``, through the real CLI in an empty working directory."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import KITTI_SEQ, require_test_data

from lidarseg_cli.datasets.semantickitti import OFFICIAL_SPLITS


def _cli(tmp_path: Path, *args: str, **extra: str) -> subprocess.CompletedProcess[str]:
    """``lidarseg ARGS`` run in the empty folder ``tmp_path/work``, without ``LIDARSEG_DATA`` unless given."""
    work = tmp_path / "work"
    work.mkdir(exist_ok=True)
    env = {k: v for k, v in os.environ.items() if k != "LIDARSEG_DATA"}
    env.update(LIDARSEG_CACHE_DIR=str(tmp_path / "cache"), **extra)
    return subprocess.run(
        [sys.executable, "-m", "lidarseg_cli", *args], capture_output=True, text=True, env=env, cwd=work, timeout=300
    )


def official_layout(root: Path) -> Path:
    """A SemanticKITTI root with every official sequence (00-21), one real scan each (symlinks); labels for 00-10."""
    require_test_data(KITTI_SEQ)
    for split, seqs in OFFICIAL_SPLITS.items():
        for seq in seqs:
            vel = root / "sequences" / seq / "velodyne"
            vel.mkdir(parents=True)
            (vel / "000000.bin").symlink_to(KITTI_SEQ / "velodyne" / "000000.bin")
            if split != "test":
                (root / "sequences" / seq / "labels").mkdir()
                (root / "sequences" / seq / "labels" / "000000.label").symlink_to(KITTI_SEQ / "labels" / "000000.label")
    return root


def _one_error(proc) -> str:
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("lidarseg: error: "), proc.stderr
    assert "Traceback" not in proc.stderr
    return lines[0]


@pytest.mark.parametrize(
    ("dataset", "archive"),
    [
        ("semantickitti", "data_odometry_velodyne.zip"),
        ("nuscenes", "nuScenes-lidarseg-all-v1.0.tar.bz2"),
        ("scribblekitti", "scribbles.zip"),
    ],
)
def test_prepare_without_data_says_where_it_looked(tmp_path: Path, dataset: str, archive: str) -> None:
    proc = _cli(tmp_path, "prepare", dataset)
    assert proc.returncode == 4, proc.stderr
    line = _one_error(proc)
    assert f"no {dataset} data found" in line and f"./data/{dataset}" in line and "$LIDARSEG_DATA" in line
    assert str(tmp_path / "work" / "data" / dataset) in line and archive in line


def test_train_without_data_is_one_line_exit_4(tmp_path: Path) -> None:
    proc = _cli(tmp_path, "train", "--preset", "minkunet-34-w32", "--amp", "--device", "cpu")
    assert proc.returncode == 4, proc.stderr[-2000:]
    line = _one_error(proc)
    assert "no semantickitti data found" in line and "./data/semantickitti" in line


def test_prepare_finds_data_in_dot_data(tmp_path: Path) -> None:
    official_layout(tmp_path / "work" / "data" / "semantickitti")
    proc = _cli(tmp_path, "prepare", "semantickitti", "--json", "-j", "1")
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert doc["root"] == str(tmp_path / "work" / "data" / "semantickitti")
    assert {s["split"]: s["scans"] for s in doc["splits"]} == {"train": 10, "val": 1, "test": 11}
    assert all(s["status"] == "built" for s in doc["splits"])


def test_lidarseg_data_comes_before_dot_data(tmp_path: Path) -> None:
    official_layout(tmp_path / "store" / "semantickitti")
    (tmp_path / "work" / "data" / "semantickitti").mkdir(parents=True)  # empty: would fail if looked at
    proc = _cli(tmp_path, "prepare", "semantickitti", "--split", "val", "--json", LIDARSEG_DATA=str(tmp_path / "store"))
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["root"] == str(tmp_path / "store" / "semantickitti")


def test_prepare_one_split_without_sequences_takes_the_official_ones(tmp_path: Path) -> None:
    root = official_layout(tmp_path / "kitti")
    proc = _cli(tmp_path, "prepare", "semantickitti", "--root", str(root), "--split", "val", "--json")
    assert proc.returncode == 0, proc.stderr
    (val,) = json.loads(proc.stdout)["splits"]
    assert val["split"] == "val" and val["scans"] == 1  # sequence 08
    proc = _cli(tmp_path, "prepare", "semantickitti", "--root", str(root), "--split", "val", "--split", "train",
                "--sequences", "08")  # fmt: skip
    assert proc.returncode == 2 and "1 --sequences for 2 --split" in proc.stderr
