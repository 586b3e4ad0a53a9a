"""One rank of a tiny distributed training run, started by ``torch.distributed.run`` or ``distributed.launch``.

Uses the engine tests' tiny data (``tests/engine/tinyrun.py``) with a per-point MLP that has a
BatchNorm layer, so SyncBatchNorm matters. Prints errors like the CLI (``lidarseg: error: ...``) and
exits with the CLI's codes.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "engine"))

import torch
import torch.nn.functional as F
from tinyrun import LABELS, TinyScans, tiny_config
from torch import nn

from lidarseg_cli.data.batch import IGNORE_INDEX, PointBatch
from lidarseg_cli.engine import distributed
from lidarseg_cli.engine.build import RunParts
from lidarseg_cli.engine.trainer import Trainer, TrainingInterrupted
from lidarseg_cli.errors import DataError, ExitCode, LidarsegError


class TinyBNNet(nn.Module):
    """Linear → BatchNorm → ReLU → Linear per point.

    No dropout, and no bias before the BN (its gradient is pure rounding noise that AdamW amplifies).
    """

    def __init__(self) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(4, 16, bias=False), nn.BatchNorm1d(16), nn.ReLU(), nn.Linear(16, 4))

    def forward(self, batch: PointBatch) -> torch.Tensor:
        return self.net(batch.points[:, :4])

    def loss(self, logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
        return F.cross_entropy(logits, labels, ignore_index=IGNORE_INDEX)


class BrokenScans(TinyScans):
    """Tiny scans whose item ``bad`` fails like an empty scan file."""

    def __init__(self, n: int, seed: int, bad: int) -> None:
        super().__init__(n, seed)
        self.bad = bad

    def __getitem__(self, index: int) -> dict[str, Any]:
        if index == self.bad:
            raise DataError(f"scan file 00/{index:06d}.bin is empty (0 points)", hint="remove it")
        return super().__getitem__(index)


def make_trainer(args: argparse.Namespace, dist: distributed.DistContext | None, hooks: list[Any]) -> Trainer:
    config = tiny_config(
        iterations=args.iterations,
        batch_size=args.batch_size,
        sync_bn=args.sync_bn,
        val_interval=args.iterations,
        checkpoint_interval=2,
        lr=0.05,
    )
    torch.manual_seed(3)
    train = TinyScans(8, 1) if args.bad_scan < 0 else BrokenScans(8, 1, args.bad_scan)
    parts = RunParts(model=TinyBNNet(), labels=LABELS, train_set=train, val_set=TinyScans(3, 2))
    return Trainer(
        config,
        parts,
        Path(args.work),
        device=torch.device("cpu"),
        backend_name="none",
        preset="tiny",
        resume=args.resume,
        progress=False,
        hooks=hooks,
        dist=dist,
    )


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--work", required=True)
    parser.add_argument("--batch-size", type=int, default=2)
    parser.add_argument("--iterations", type=int, default=6)
    parser.add_argument("--sync-bn", action="store_true")
    parser.add_argument("--resume", action="store_true")
    parser.add_argument("--bad-scan", type=int, default=-1)
    parser.add_argument("--signal-rank", type=int, default=-1)
    parser.add_argument("--signal-step", type=int, default=0)
    parser.add_argument("--signal", default="SIGKILL")
    parser.add_argument("--timeout", type=float, default=20.0)
    args = parser.parse_args()
    ctx = distributed.context_from_env(args.timeout)

    def hook(trainer: Trainer, event: str) -> None:
        if event == "step" and ctx.rank == args.signal_rank and trainer.state.step == args.signal_step:
            os.kill(os.getpid(), getattr(signal, args.signal))

    status = int(ExitCode.OK)
    try:
        distributed.init(ctx, torch.device("cpu"))
        make_trainer(args, ctx, [hook]).run()
    except TrainingInterrupted as exc:
        if ctx.is_main:
            sys.stderr.write(f"interrupted at step {exc.step}; checkpoint saved to {exc.checkpoint}\n")
        status = int(ExitCode.INTERRUPTED)
    except LidarsegError as exc:
        sys.stderr.write(f"lidarseg: error: {exc.one_line()}\n")
        status = int(exc.exit_code)
    except BaseException:
        status = 1  # a bug: Python prints the traceback and exits 1
        raise
    finally:
        distributed.shutdown(exit_status=status)  # as the CLI does: the rank ends without Python's teardown
    return status


if __name__ == "__main__":
    sys.exit(main())
