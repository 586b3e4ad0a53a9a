"""The real ``lidarseg train`` CLI under ``--nproc 2`` and under ``torch.distributed.run`` (gloo, CPU).

``test_ddp.py`` checks the engine's DDP semantics with a tiny script; here the whole command runs:
preset resolution, synthetic data generation on first use (by both ranks at once), the launcher,
rank-0-only output, and that both launchers give the same 2-process run.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from lidarseg_cli.engine import checkpoint as ckpt

ITERATIONS = 4


def tiny_run(data: Path) -> list[str]:
    """``train`` arguments of a 4-step, 4-scan synthetic quickstart run (2 steps per epoch at 2 ranks)."""
    sets = [
        f"dataset.root={json.dumps(str(data))}",
        "dataset.synthetic.train_scans=4",
        "dataset.synthetic.val_scans=2",
        "dataset.synthetic.test_scans=0",
        "dataset.voxel_size=0.4",
        "dataset.cache=false",
        f"train.iterations={ITERATIONS}",
        "train.batch_size=1",
        f"train.val_interval={ITERATIONS}",
        "train.checkpoint_interval=2",
        "train.log_interval=1",
    ]
    return ["train", "--preset", "quickstart", "--device", "cpu", *[a for s in sets for a in ("--set", s)], "--json"]


def run(cmd: list[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}  # one thread per rank
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=cwd, env=env)


def check_one_rank0_run(proc: subprocess.CompletedProcess[str], work: Path) -> None:
    """Exit 0, one JSON summary, one set of files, a log of each step once, and world size 2 recorded."""
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads(proc.stdout)  # exactly one JSON document: rank 1 prints nothing
    assert summary["schema"] == "lidarseg.train/1" and summary["steps"] == ITERATIONS
    assert sorted(p.name for p in work.iterdir()) == ["best.pt", "config.json", "last.pt", "metrics.jsonl"]
    assert proc.stderr.count("x 2 processes") == 1 and proc.stderr.count(f"validation at step {ITERATIONS}:") == 1
    records = [json.loads(line) for line in (work / "metrics.jsonl").read_text().splitlines()]
    train = [r for r in records if r["type"] == "train"]
    assert [r["step"] for r in train] == list(range(1, ITERATIONS + 1))  # written once, by rank 0
    assert [r["step"] for r in records if r["type"] == "val"] == [ITERATIONS]
    # 4 scans / (2 ranks x batch 1) = 2 steps per epoch (one process would make it 4)
    assert [r["epoch"] for r in train] == [0, 0, 1, 1]
    assert next(r for r in records if r["type"] == "val")["epoch"] == pytest.approx(ITERATIONS / 2)
    state = ckpt.load_checkpoint(work / "last.pt")["state"]
    assert state["world_size"] == 2 and len(state["rng"]["ranks"]) == 2 and state["step"] == ITERATIONS


@pytest.fixture(scope="module")
def nproc_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, subprocess.CompletedProcess[str]]:
    """``python -m lidarseg_cli train --nproc 2``, generating the synthetic data on first use."""
    root = tmp_path_factory.mktemp("cli_nproc")
    data, work = root / "data", root / "work"
    proc = run([sys.executable, "-m", "lidarseg_cli", *tiny_run(data), "--nproc", "2", "-w", str(work)], root)
    return data, work, proc


def test_nproc_2_trains_once_from_rank_0(nproc_run: tuple[Path, Path, subprocess.CompletedProcess[str]]) -> None:
    data, work, proc = nproc_run
    check_one_rank0_run(proc, work)
    assert sorted(p.name for p in work.parent.iterdir()) == ["data", "work"]  # nothing else, e.g. from rank 1
    assert json.loads((data / "synthetic.json").read_text())["scans"] == {"train": 4, "val": 2, "test": 0}


def test_torchrun_runs_the_same_two_process_training(
    nproc_run: tuple[Path, Path, subprocess.CompletedProcess[str]], tmp_path: Path
) -> None:
    data, reference, _ = nproc_run
    work = tmp_path / "work"
    launcher = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2"]
    proc = run([*launcher, "-m", "lidarseg_cli", *tiny_run(data), "-w", str(work)], tmp_path)
    check_one_rank0_run(proc, work)
    assert [p.name for p in tmp_path.iterdir()] == ["work"]
    # the same seeds, data order and gradient averaging: the weights of the --nproc 2 run
    a, b = ckpt.load_checkpoint(work / "last.pt")["model"], ckpt.load_checkpoint(reference / "last.pt")["model"]
    assert a["state_dict"].keys() == b["state_dict"].keys()
    for key, value in a["state_dict"].items():
        assert torch.equal(value, b["state_dict"][key]), key


def threads_per_rank(
    data: Path, root: Path, *extra: str, omp: int | None = None, nproc: int = 2
) -> tuple[list[int], subprocess.CompletedProcess[str]]:
    """A 1-step run of the CLI with ``OMP_NUM_THREADS`` unset (or ``omp``); each rank's recorded thread count."""
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    if omp is not None:
        env["OMP_NUM_THREADS"] = str(omp)
    root.mkdir(parents=True, exist_ok=True)
    work = root / "work"
    # one step of the example plugin's tiny sparse net on coarse voxels: these runs only check the recorded thread
    # counts, so the run is kept cheap (an oversubscribed rank, as with OMP_NUM_THREADS above the cores per rank,
    # is slow on a 0.4 m grid, and the preset's MinkUNet writes two 65 MB checkpoints per run)
    tiny_net = ["model.family=tinyvoxel", "model.variant=base", "model.options={}"]
    sets = ["train.iterations=1", "train.val_interval=1", "dataset.voxel_size=2.0", *tiny_net]
    short = [a for s in sets for a in ("--set", s)]
    launcher = ["--nproc", str(nproc)] if nproc > 1 else []
    cmd = [sys.executable, "-m", "lidarseg_cli", *tiny_run(data), *short, *launcher, *extra, "-w", str(work)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=root, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads((work / "config.json").read_text())["threads_per_rank"], proc


def per_rank_default() -> int:
    """What ``--nproc 2`` gives each rank on this machine: the cores shared out, at least one."""
    return max(1, len(os.sched_getaffinity(0)) // 2)


def test_nproc_shares_the_cores_between_the_ranks(
    nproc_run: tuple[Path, Path, subprocess.CompletedProcess[str]], tmp_path: Path
) -> None:
    # without OMP_NUM_THREADS each rank used to keep one thread per core of the whole machine
    threads, _ = threads_per_rank(nproc_run[0], tmp_path)
    assert threads == [per_rank_default()] * 2


@pytest.mark.slow
def test_omp_num_threads_and_then_threads_option_win_over_the_default(
    nproc_run: tuple[Path, Path, subprocess.CompletedProcess[str]], tmp_path: Path
) -> None:
    data, default = nproc_run[0], per_rank_default()
    threads, _ = threads_per_rank(data, tmp_path / "omp", omp=default + 1)
    assert threads == [default + 1] * 2
    # --threads beats OMP_NUM_THREADS
    threads, _ = threads_per_rank(data, tmp_path / "option", "--threads", str(default), omp=default + 1)
    assert threads == [default] * 2
    # one process: --threads applies too
    threads, _ = threads_per_rank(data, tmp_path / "single", "--threads", str(default), omp=default + 1, nproc=1)
    assert threads == [default]
