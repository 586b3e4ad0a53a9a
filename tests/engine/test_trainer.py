"""The training loop with a tiny MLP: learning, determinism, kill/resume equality, interrupts."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch
from tinyrun import tiny_trainer

from lidarseg_cli.engine import checkpoint as ckpt
from lidarseg_cli.engine.trainer import Trainer, TrainingInterrupted
from lidarseg_cli.errors import ConfigError


def _log(work: Path) -> list[dict]:
    return [json.loads(line) for line in (work / "metrics.jsonl").read_text().splitlines()]


def _losses(work: Path) -> list[float]:
    return [r["loss"] for r in _log(work) if r["type"] == "train"]


def _weights(trainer: Trainer) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in trainer.model.state_dict().items()}


def test_trains_logs_and_keeps_checkpoints(tmp_path: Path) -> None:
    trainer = tiny_trainer(tmp_path, iterations=40, val_interval=20)
    summary = trainer.run()
    assert summary["steps"] == 40
    losses = _losses(tmp_path)
    assert len(losses) == 40
    assert sum(losses[-5:]) / 5 < 0.7 * sum(losses[:5]) / 5
    vals = [r for r in _log(tmp_path) if r["type"] == "val"]
    assert [v["step"] for v in vals] == [20, 40]
    assert vals[-1]["aacc"] > 0.6  # quadrants are easy
    assert set(summary["checkpoints"]) == {"last.pt", "best.pt"}
    best = ckpt.load_checkpoint(tmp_path / "best.pt")
    assert best["state"]["best_miou"] == pytest.approx(summary["best_miou"])
    assert best["config"]["train"]["iterations"] == 40
    assert json.loads((tmp_path / "config.json").read_text())["config"]["train"]["seed"] == 3
    # OneCycle stepped per iteration: the LR rises to max, then falls below the start
    lrs = [r["lr"] for r in _log(tmp_path) if r["type"] == "train"]
    peak = max(range(40), key=lambda i: lrs[i])
    assert lrs[peak] == pytest.approx(0.05, rel=0.05) and 5 <= peak <= 10
    assert lrs[-1] < lrs[0]


def test_same_seed_gives_identical_losses(tmp_path: Path) -> None:
    a = tiny_trainer(tmp_path / "a")
    a.run()
    b = tiny_trainer(tmp_path / "b")
    b.run()
    assert _losses(tmp_path / "a") == _losses(tmp_path / "b")
    for (ka, va), (kb, vb) in zip(_weights(a).items(), _weights(b).items(), strict=True):
        assert ka == kb and torch.equal(va, vb)
    c = tiny_trainer(tmp_path / "c", seed=4)
    c.run()
    assert _losses(tmp_path / "c") != _losses(tmp_path / "a")


_KILL_SCRIPT = """
import os, signal, sys
sys.path.insert(0, {tests!r})
from pathlib import Path
from tinyrun import tiny_trainer

def hook(trainer, event):
    if event == "checkpoint" and trainer.state.step == {kill_at}:
        os.kill(os.getpid(), signal.SIGKILL)

tiny_trainer(Path({work!r}), hooks=[hook]).run()
"""


def test_sigkilled_run_resumes_to_identical_weights(tmp_path: Path) -> None:
    reference = tiny_trainer(tmp_path / "ref")
    reference.run()

    work = tmp_path / "killed"
    script = _KILL_SCRIPT.format(tests=str(Path(__file__).parent), kill_at=6, work=str(work))
    proc = subprocess.run([sys.executable, "-c", textwrap.dedent(script)], capture_output=True, text=True)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    assert ckpt.load_checkpoint(work / "last.pt")["state"]["step"] == 6  # mid-epoch: 5 steps per epoch

    resumed = tiny_trainer(work, resume=True)
    summary = resumed.run()
    assert summary["steps"] == 12
    for (k, v), (_, w) in zip(_weights(reference).items(), _weights(resumed).items(), strict=True):
        assert torch.equal(v, w), k
    assert _losses(work) == _losses(tmp_path / "ref")  # the log is continuous, without duplicates
    assert resumed.optimizer.param_groups[0]["lr"] == reference.optimizer.param_groups[0]["lr"]


def test_sigterm_saves_and_reports(tmp_path: Path) -> None:
    def hook(trainer: Trainer, event: str) -> None:
        if event == "step" and trainer.state.step == 5:
            os.kill(os.getpid(), signal.SIGTERM)

    with pytest.raises(TrainingInterrupted) as info:
        tiny_trainer(tmp_path, hooks=[hook]).run()
    assert info.value.step == 5 and info.value.signum == signal.SIGTERM
    assert ckpt.load_checkpoint(tmp_path / "last.pt")["state"]["step"] == 5
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # handlers restored
    assert tiny_trainer(tmp_path, resume=True).run()["steps"] == 12


def test_resume_refuses_a_different_config(tmp_path: Path) -> None:
    tiny_trainer(tmp_path, iterations=4).run()
    with pytest.raises(ConfigError, match=r"train\.lr"):
        tiny_trainer(tmp_path, iterations=4, lr=0.1, resume=True).run()


def test_epoch_mode_validates_per_epoch_and_amp_runs(tmp_path: Path) -> None:
    trainer = tiny_trainer(tmp_path, iterations=None, epochs=2, val_interval=1, checkpoint_interval=0, amp=True)
    summary = trainer.run()
    assert summary["steps"] == 10 and summary["amp"] is True
    assert [r["step"] for r in _log(tmp_path) if r["type"] == "val"] == [5, 10]


def test_tensorboard_is_optional(tmp_path: Path) -> None:
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        with pytest.raises(ConfigError, match="tensorboard"):
            tiny_trainer(tmp_path, tensorboard=True).run()
    else:
        tiny_trainer(tmp_path, tensorboard=True).run()
        assert any((tmp_path / "tensorboard").iterdir())
