"""Distributed training on CPU with gloo and 2 processes: equivalence, failures, interrupts, sampling."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from lidarseg_cli.engine import checkpoint as ckpt
from lidarseg_cli.engine.distributed import exit_status
from lidarseg_cli.engine.loader import ResumableSampler

HERE = Path(__file__).resolve().parent
SCRIPT = HERE / "ddp_tiny.py"
sys.path.insert(0, str(HERE))
from ddp_tiny import make_trainer  # noqa: E402


def torchrun(work: Path, *extra: str, timeout: float = 90) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2"]
    cmd = [*cmd, "--monitor-interval", "0.2", str(SCRIPT), "--work", str(work), *extra]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)


def launched(work: Path, *extra: str, timeout: float = 90, grace_s: float = 15) -> subprocess.CompletedProcess[str]:
    """The ``--nproc`` launcher around the tiny script (2 ranks); ``grace_s``: the launcher's wait for the
    other ranks after a rank failed, before it stops them."""
    code = (
        "import sys; from lidarseg_cli.engine.distributed import launch; "
        f"sys.exit(launch(2, [sys.executable, {str(SCRIPT)!r}, *sys.argv[1:]], grace_s={grace_s}))"
    )
    cmd = [sys.executable, "-c", code, "--work", str(work), *extra]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)


def weights(path: Path) -> dict[str, torch.Tensor]:
    return ckpt.load_checkpoint(path)["model"]["state_dict"]


def losses(work: Path) -> list[float]:
    lines = (work / "metrics.jsonl").read_text().splitlines()
    return [r["loss"] for r in map(json.loads, lines) if r["type"] == "train"]


def single(work: Path, batch_size: int, iterations: int = 6) -> Path:
    args = argparse.Namespace(
        work=str(work), iterations=iterations, batch_size=batch_size, sync_bn=True, resume=False, bad_scan=-1
    )
    make_trainer(args, None, []).run()
    return work


@pytest.fixture(scope="module")
def ddp_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """2 ranks x batch 2 with SyncBatchNorm, 6 steps, via torch.distributed.run."""
    work = tmp_path_factory.mktemp("ddp")
    proc = torchrun(work, "--sync-bn")
    assert proc.returncode == 0, proc.stderr[-3000:]
    return work


def test_two_ranks_match_one_process_with_twice_the_batch(ddp_run: Path, tmp_path: Path) -> None:
    ref = single(tmp_path / "one", batch_size=4)
    a, b = weights(ddp_run / "last.pt"), weights(ref / "last.pt")
    assert a.keys() == b.keys()
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=1e-4, atol=2e-6, msg=key)
    assert losses(ddp_run) == pytest.approx(losses(ref), rel=1e-5)  # the logged loss is the global mean
    # the same run with half the batch in one process is a different run: the comparison can fail
    half = weights(single(tmp_path / "half", batch_size=2) / "last.pt")
    assert not torch.allclose(half["net.0.weight"], a["net.0.weight"], atol=1e-4)
    state = ckpt.load_checkpoint(ddp_run / "last.pt")["state"]
    assert state["world_size"] == 2 and len(state["rng"]["ranks"]) == 2
    assert not torch.equal(state["rng"]["ranks"][0]["torch"], state["rng"]["ranks"][1]["torch"])  # per-rank seeds


def test_sigterm_on_one_rank_saves_once_and_resume_matches(ddp_run: Path, tmp_path: Path) -> None:
    work = tmp_path / "int"
    proc = launched(work, "--sync-bn", "--signal-rank", "1", "--signal-step", "3", "--signal", "SIGTERM")
    assert proc.returncode == 130, proc.stderr[-3000:]
    # the signal came after step 3's consensus: every rank agrees to stop at the next one
    assert proc.stderr.count("interrupted at step 4") == 1  # rank 0 alone reports and saves
    assert ckpt.load_checkpoint(work / "last.pt")["state"]["step"] == 4
    proc = launched(work, "--sync-bn", "--resume")
    assert proc.returncode == 0, proc.stderr[-3000:]
    a, b = weights(work / "last.pt"), weights(ddp_run / "last.pt")
    for key in a:
        assert torch.equal(a[key], b[key]), key
    assert losses(work) == losses(ddp_run)


@pytest.mark.parametrize("how", ["SIGKILL", "SIGSTOP"])
def test_a_dead_or_hung_rank_ends_the_run_with_a_clear_error(tmp_path: Path, how: str) -> None:
    started = time.monotonic()
    # a stopped rank never exits by itself: the launcher stops it when the grace after rank 0's failure is
    # over, so a short one there; with a killed rank, rank 0 itself must notice the loss within the grace
    grace = 1 if how == "SIGSTOP" else 15
    args = ("--signal-rank", "1", "--signal-step", "2", "--signal", how, "--timeout", "4")
    proc = launched(tmp_path / how, *args, grace_s=grace)
    assert time.monotonic() - started < 60
    assert proc.returncode != 0
    lines = [line for line in proc.stderr.splitlines() if line.startswith("lidarseg: error: rank 0")]
    assert lines, proc.stderr[-3000:]
    assert ("timed out" if how == "SIGSTOP" else "lost the other ranks") in lines[0]
    assert "Traceback" not in proc.stderr
    if how == "SIGKILL":
        assert "rank 1 was killed by SIGKILL" in proc.stderr and proc.returncode == 128 + 9
    else:
        assert "rank 1 did not exit after rank failure; stopping it" in proc.stderr, proc.stderr[-3000:]


def test_a_bad_scan_on_one_rank_stops_every_rank_at_the_same_step(tmp_path: Path) -> None:
    proc = launched(tmp_path / "bad", "--bad-scan", "5", "--timeout", "20")
    assert proc.returncode == 4, proc.stderr[-3000:]  # the root cause's code, not the peers' 7
    errors = [line for line in proc.stderr.splitlines() if line.startswith("lidarseg: error:")]
    assert len(errors) == 2 and "Traceback" not in proc.stderr
    assert any("is empty" in e and "failed at step" not in e for e in errors)
    peer = next(e for e in errors if "failed at step" in e)
    assert "00/000005.bin is empty" in peer


def test_sampler_splits_each_global_batch_across_ranks() -> None:
    single_rank = ResumableSampler(10, 4, seed=3, shuffle=True)
    ranks = [ResumableSampler(10, 2, seed=3, shuffle=True, rank=r, world_size=2) for r in range(2)]
    order = single_rank.order(1)
    for s in ranks:
        s.set_epoch(1)
    r0, r1 = list(ranks[0]), list(ranks[1])
    assert len(r0) == len(r1) == 6  # ceil(10 / 4) = 3 steps of 2 per rank, padded by wrapping
    for step in range(2):
        assert sorted(r0[2 * step : 2 * step + 2] + r1[2 * step : 2 * step + 2]) == sorted(
            order[4 * step : 4 * step + 4]
        )
    assert r0[4:] + r1[4:] == order[8:] + order[:2]
    ranks[1].set_epoch(1, start_batch=2)
    assert list(ranks[1]) == r1[4:] and len(ranks[1]) == 2


def test_exit_status() -> None:
    assert exit_status([0, 0], [0, 1]) == 0
    assert exit_status([130, 130], [1, 0]) == 130
    assert exit_status([7, 4], [1, 0]) == 4
    assert exit_status([7, -9], [1, 0]) == 137
    assert exit_status([7, 7], [0, 1]) == 7
