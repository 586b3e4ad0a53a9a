"""The training loop: AdamW + OneCycle per iteration, AMP, periodic validation, checkpoints, resume.

Reproducibility contract (CPU, ``num_workers = 0``): for a fixed seed two runs produce identical
losses, and a run killed at any checkpoint and resumed with ``--resume`` ends with exactly the
weights of an uninterrupted run. This holds because the data order of an epoch depends on
``(seed, epoch)`` only (:mod:`lidarseg_cli.engine.loader`), and a checkpoint carries the optimizer,
scheduler and grad-scaler state, the step count and the torch/NumPy/Python RNG states.

Interrupts: the first Ctrl-C (or SIGTERM) finishes the current step, writes ``last.pt`` and raises
:class:`TrainingInterrupted`; a second Ctrl-C aborts at once without saving.

Distributed (``dist`` = a :class:`~lidarseg_cli.engine.distributed.DistContext` of several ranks):
the loss runs under DistributedDataParallel, each step starts with a consensus all-reduce (failures,
stop requests, loss weights), validation confusions are summed over ranks, and only rank 0 writes
checkpoints (with every rank's RNG states), logs and progress. See :mod:`lidarseg_cli.engine.distributed`.
"""

from __future__ import annotations

import contextlib
import json
import math
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from lidarseg_cli.backends.base import WEIGHT_LAYOUT
from lidarseg_cli.config.schema import RunConfig
from lidarseg_cli.data.batch import PointBatch
from lidarseg_cli.engine import checkpoint as ckpt
from lidarseg_cli.engine import distributed
from lidarseg_cli.engine.distributed import SINGLE, DistContext
from lidarseg_cli.engine.evaluation import autocast, confusion_over, reduce_confusion
from lidarseg_cli.engine.loader import TrainLoader, eval_loader, rank_seed, rank_shard
from lidarseg_cli.engine.optim import adamw
from lidarseg_cli.engine.parts import RunParts
from lidarseg_cli.errors import ConfigError, DataError, DistributedError, LidarsegError
from lidarseg_cli.metrics.confusion import SegMetrics, compute_metrics
from lidarseg_cli.models.losses import supervised_loss

LAST = "last.pt"
BEST = "best.pt"
METRICS_LOG = "metrics.jsonl"
CONFIG_FILE = "config.json"

RESUME_IGNORED_KEYS = ("backend.name", "train.num_workers", "train.log_interval", "train.tensorboard")
"""Config keys that may differ between a run and its resumption (they do not change the result)."""

Hook = Callable[["Trainer", str], None]
"""Called as ``hook(trainer, event)`` with event ``"step"``, ``"validation"`` or ``"checkpoint"``."""


class TrainingInterrupted(Exception):
    """Raised after Ctrl-C / SIGTERM once ``last.pt`` has been written."""

    def __init__(self, step: int, checkpoint: Path, signum: int) -> None:
        super().__init__(f"interrupted at step {step}; checkpoint written to {checkpoint}")
        self.step = step
        self.checkpoint = checkpoint
        self.signum = signum


@dataclass
class TrainState:
    """Progress of a run, saved in every checkpoint."""

    step: int = 0
    best_miou: float = -math.inf
    best_step: int | None = None
    last_loss: float | None = None
    last_metrics: dict[str, Any] | None = None
    checkpoints: list[str] = field(default_factory=list)


class _StopFlag:
    """SIGINT/SIGTERM → a flag checked between steps; a second SIGINT raises KeyboardInterrupt."""

    def __init__(self) -> None:
        self.signum: int | None = None

    @contextlib.contextmanager
    def installed(self) -> Iterator[None]:
        if threading.current_thread() is not threading.main_thread():
            yield
            return

        def handler(signum: int, frame: Any) -> None:
            if self.signum is not None and signum == signal.SIGINT:
                raise KeyboardInterrupt
            self.signum = signum
            sys.stderr.write("\nlidarseg: finishing the current step, then saving (Ctrl-C again to abort)\n")

        previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            yield
        finally:
            for s, h in previous.items():
                signal.signal(s, h)


def _json_line(path: Path, record: dict[str, Any]) -> None:
    def clean(v: Any) -> Any:
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, list | tuple):
            return [clean(x) for x in v]
        return v

    with open(path, "a", encoding="utf-8") as f:
        f.write(json.dumps(clean(record), allow_nan=False) + "\n")


def _truncate_log(path: Path, step: int) -> None:
    """Drop log records of steps after ``step`` (a killed run logged steps a resume will redo)."""
    if not path.is_file():
        return
    kept = []
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            if int(json.loads(line).get("step", 0)) <= step:
                kept.append(line)
        except (ValueError, AttributeError):
            continue
    path.write_text("".join(f"{line}\n" for line in kept), encoding="utf-8")


def seed_everything(seed: int) -> None:
    """Seed the torch, NumPy and Python global RNGs."""
    import random

    import numpy as np

    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)


def config_diff(a: dict[str, Any], b: dict[str, Any]) -> list[str]:
    """Dotted keys whose values differ between two config dumps."""
    from lidarseg_cli.config.presets import flatten

    fa, fb = flatten(a), flatten(b)
    return sorted(k for k in set(fa) | set(fb) if fa.get(k) != fb.get(k) and k not in RESUME_IGNORED_KEYS)


class Trainer:
    """One training run in ``work_dir``."""

    def __init__(
        self,
        config: RunConfig,
        parts: RunParts,
        work_dir: Path,
        *,
        device: torch.device,
        backend_name: str,
        preset: str = "",
        resume: bool = False,
        progress: bool = True,
        hooks: list[Hook] | None = None,
        console: Any = None,
        dist: DistContext | None = None,
    ) -> None:
        self.config = config
        self.parts = parts
        self.dist = dist or SINGLE
        self.model = parts.model.to(device)
        if config.train.sync_bn and self.dist.enabled:
            self.model = distributed.convert_sync_batchnorm(self.model)
        self._ddp: nn.Module | None = None  # DistributedDataParallel around the loss, made by run()
        self._agreed_stop = False
        self.labels = parts.labels
        self.work_dir = Path(work_dir)
        self.device = device
        self.backend_name = backend_name
        self.preset = preset
        self.resume = resume
        self.progress = progress and self.dist.is_main
        self.hooks = list(hooks or [])
        self.console = console
        self.state = TrainState()
        t = config.train
        self.amp = bool(t.amp)
        self.loader = TrainLoader(
            parts.train_set,
            batch_size=t.batch_size,
            seed=t.seed,
            num_workers=t.num_workers,
            rank=self.dist.rank,
            world_size=self.dist.world_size,
        )
        self.steps_per_epoch = len(self.loader)
        self.total_steps = t.iterations if t.iterations is not None else (t.epochs or 1) * self.steps_per_epoch
        self.optimizer = self._optimizer()
        self.scheduler = self._scheduler()
        self.scaler = torch.amp.GradScaler(device.type, enabled=self.amp and device.type == "cuda")
        self._stop = _StopFlag()
        self._tb: Any = None
        self.semi: Any = parts.semi  # lidarseg_cli.engine.semi.SemiSupervisor
        if self.semi is not None:
            self.semi.attach(self)

    # -- construction ----------------------------------------------------------------------------
    def _optimizer(self) -> torch.optim.Optimizer:
        t = self.config.train
        params = [p for p in self.model.parameters() if p.requires_grad]
        if t.optimizer == "sgd":
            return torch.optim.SGD(params, lr=t.lr, momentum=t.momentum, weight_decay=t.weight_decay)
        return adamw(params, lr=t.lr, betas=t.betas, weight_decay=t.weight_decay, eps=t.eps)

    def _scheduler(self) -> torch.optim.lr_scheduler.LRScheduler:
        t = self.config.train
        if t.schedule == "onecycle":
            return torch.optim.lr_scheduler.OneCycleLR(
                self.optimizer,
                max_lr=t.lr,
                total_steps=self.total_steps,
                pct_start=t.pct_start,
                div_factor=t.div_factor,
                final_div_factor=t.final_div_factor,
                cycle_momentum=False,
            )
        if t.schedule == "cosine":
            return torch.optim.lr_scheduler.CosineAnnealingLR(self.optimizer, T_max=self.total_steps)
        return torch.optim.lr_scheduler.LambdaLR(self.optimizer, lambda _: 1.0)

    # -- checkpoints -----------------------------------------------------------------------------
    def checkpoint_record(self) -> ckpt.CheckpointRecord | None:
        """Everything needed to evaluate the model or continue the run.

        Under DDP a collective (every rank's RNG states are gathered); ``None`` on ranks other than 0.
        """
        ranks = self._rank_rng_states()
        if not self.dist.is_main:
            return None
        cfg = self.config
        return ckpt.CheckpointRecord(
            model=ckpt.ModelWeights(
                family=cfg.model.family,
                variant=cfg.model.variant,
                num_classes=self.labels.num_classes,
                class_names=list(self.labels.class_names),
                state_dict={k: v.detach().cpu() for k, v in self.model.state_dict().items()},
            ),
            backend=self.backend_name,
            weight_layout=WEIGHT_LAYOUT,
            dataset=self.labels,
            preset=self.preset,
            config=cfg.model_dump(mode="json"),
            state=ckpt.TrainingState(
                step=self.state.step,
                epoch=self.state.step // self.steps_per_epoch,
                total_steps=self.total_steps,
                optimizer=self.optimizer.state_dict(),
                scheduler=self.scheduler.state_dict(),
                grad_scaler=self.scaler.state_dict(),
                rng=ckpt.RngStreams.capture(),
                loader={"seed": cfg.train.seed, "step": self.state.step},
                rank_rngs=None if ranks is None else [ckpt.RngStreams.from_dict(r) for r in ranks],
                best_miou=None if self.state.best_step is None else self.state.best_miou,
                best_step=self.state.best_step,
                last_loss=self.state.last_loss,
                metrics=self.state.last_metrics,
                world_size=self.dist.world_size,
            ),
            teacher=None if self.semi is None else self.semi.teacher_weights(),
            semi=None if self.semi is None else self.semi.checkpoint_entry(),
        )

    def _rank_rng_states(self) -> list[Any] | None:
        """Every rank's RNG states (plain dicts), on rank 0 (``None`` for a single process)."""
        if not self.dist.enabled:
            return None
        local = ckpt.RngStreams.capture().to_dict()
        return distributed.gather_to_main(self.dist, local, "while gathering RNG states for a checkpoint")

    def save(self, name: str = LAST) -> Path:
        """Write the run's checkpoint ``name`` now (under DDP a collective; rank 0 writes)."""
        return self._write(name, self.checkpoint_record())

    def _write(self, name: str, record: ckpt.CheckpointRecord | None, same_as: str | None = None) -> Path:
        """Write ``record`` (``None`` on ranks other than 0, which write nothing) as ``name``.

        ``same_as``: the checkpoint of that name was just written from this very record, so
        ``name`` becomes a copy of its file (a hard link where possible) instead of a second
        serialisation.
        """
        path = self.work_dir / name
        if record is not None:  # rank 0
            try:
                if same_as is not None:
                    ckpt.duplicate_checkpoint(self.work_dir / same_as, path)
                else:
                    ckpt.save(record, path)
            except OSError as exc:
                raise DataError(
                    f"cannot write checkpoint {path}: {exc.strerror or exc}",
                    hint="free disk space or pass a writable --work-dir; the previous checkpoint is intact",
                ) from exc
        if name not in self.state.checkpoints:
            self.state.checkpoints.append(name)
        self._emit("checkpoint")
        return path

    def _restore(self) -> None:
        path = self.work_dir / LAST
        record = self._load_for_resume(path)
        record.check_compatible(
            path,
            family=self.config.model.family,
            variant=self.config.model.variant,
            num_classes=self.labels.num_classes,
        )
        differing = config_diff(record.config or {}, self.config.model_dump(mode="json"))
        if differing:
            raise ConfigError(
                f"--resume: the configuration differs from the run in {self.work_dir} in: {', '.join(differing)}",
                hint="resume with the same --preset, --set and --seed as the original run",
            )
        state = record.state
        if state.total_steps is None or state.optimizer is None or state.scheduler is None or state.rng is None:
            raise DataError(f"--resume: {path} has no training state to resume from", hint="start a new run")
        if state.total_steps != self.total_steps:
            raise DataError(
                f"--resume: {path} was written for {state.total_steps} steps, this run has {self.total_steps}",
                hint="the training split changed size; resume on the same data",
            )
        if state.world_size != self.dist.world_size:
            raise ConfigError(
                f"--resume: {path} was written by {state.world_size} process(es), this run has "
                f"{self.dist.world_size}; the data order would differ",
                hint="resume with the same number of processes (--nproc / torchrun --nproc-per-node x nodes)",
            )
        ckpt.load_state_dict_checked(self.model, record.model.state_dict, path)
        if self.semi is not None:
            self.semi.restore(record, path)
        self.optimizer.load_state_dict(state.optimizer)
        self.scheduler.load_state_dict(state.scheduler)
        if state.grad_scaler is not None:
            self.scaler.load_state_dict(state.grad_scaler)
        state.rng.apply()
        if self.dist.enabled and state.rank_rngs:  # each rank continues its own streams
            state.rank_rngs[self.dist.rank].apply()
        self.state.step = state.step
        self.state.best_miou = -math.inf if state.best_miou is None else state.best_miou
        self.state.best_step = state.best_step
        self.state.last_loss = state.last_loss
        self.state.last_metrics = state.metrics
        self.state.checkpoints = [n for n in (LAST, BEST) if (self.work_dir / n).is_file()]
        if self.dist.is_main:
            _truncate_log(self.work_dir / METRICS_LOG, self.state.step)

    def _load_for_resume(self, path: Path) -> ckpt.CheckpointRecord:
        """``last.pt``; under DDP read by rank 0 and broadcast (the other nodes need no copy)."""
        if not self.dist.enabled:
            return ckpt.load(path)
        result: tuple[str, Any] = ("ok", None)
        if self.dist.is_main:
            try:
                result = ("ok", ckpt.load(path))
            except LidarsegError as exc:
                result = ("error", exc.one_line())
                distributed.broadcast_from_main(self.dist, result, "while sharing the checkpoint to resume")
                raise
        result = distributed.broadcast_from_main(self.dist, result, "while sharing the checkpoint to resume")
        if result[0] == "error":
            raise DistributedError(f"rank 0 could not resume: {result[1]}")
        return result[1]

    # -- loop ------------------------------------------------------------------------------------
    def _emit(self, event: str) -> None:
        for hook in self.hooks:
            hook(self, event)

    def _log(self, record: dict[str, Any]) -> None:
        if not self.dist.is_main:
            return
        _json_line(self.work_dir / METRICS_LOG, {"time": time.time(), **record})
        if self._tb is not None:
            prefix = record.get("type", "train")
            for key, value in record.items():
                if isinstance(value, int | float) and key not in ("step", "epoch", "time"):
                    self._tb.add_scalar(f"{prefix}/{key}", value, record["step"])

    def _open_tensorboard(self) -> None:
        if not self.config.train.tensorboard or not self.dist.is_main:
            return
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError as exc:
            raise ConfigError(
                "train.tensorboard = true but the tensorboard package is not installed",
                hint="pip install tensorboard, or --set train.tensorboard=false",
            ) from exc
        self._tb = SummaryWriter(log_dir=str(self.work_dir / "tensorboard"))

    def supervised_loss(self, batch: PointBatch) -> torch.Tensor:
        """The model's supervised loss on a labelled batch (the segmentor contract's ``training_loss``)."""
        return supervised_loss(self.model, batch, self.labels.ignore_index)

    def _step_loss(self, batch: PointBatch) -> torch.Tensor:
        """The loss of one training batch (what DistributedDataParallel runs as its forward)."""
        return self.supervised_loss(batch) if self.semi is None else self.semi.loss(self, batch)

    def train_step(self, batch: PointBatch | None, failure: LidarsegError | None = None) -> float:
        """One optimisation step; returns the loss (under DDP: the loss of the whole global batch).

        Under DDP two small consensus all-reduces frame the collective forward/backward: before it,
        a rank whose batch failed (``failure``) makes every rank stop at this step; after the
        backward, a failed or non-finite loss does (that rank back-propagates zeros meanwhile).
        """
        self.model.train()
        self.optimizer.zero_grad(set_to_none=True)
        if failure is None and batch is not None:
            try:
                batch = batch.to(self.device)
            except LidarsegError as exc:
                failure = exc
        if failure is not None and not self.dist.enabled:
            raise failure
        share = 1.0
        if self.dist.enabled:
            share = self._agree(batch, failure).weight_share
        assert batch is not None
        try:
            with autocast(self.device, self.amp):
                loss = (self._step_loss(batch) if self._ddp is None else self._ddp(batch)).float()
            if not torch.isfinite(loss):
                raise ConfigError(
                    f"the training loss became {loss.item()} at step {self.state.step + 1}",
                    hint="lower train.lr, or try --no-amp",
                )
        except LidarsegError as exc:
            if not self.dist.enabled:
                raise
            failure, loss = exc, sum((p.sum() * 0.0 for p in self.model.parameters()), torch.zeros(()))
        self.scaler.scale(loss * share).backward()
        mean_loss = None
        if self.dist.enabled:
            mean_loss = self._agree(batch, failure, loss, after_backward=True).mean_loss
        if self.config.train.grad_clip is not None:
            self.scaler.unscale_(self.optimizer)
            nn.utils.clip_grad_norm_(self.model.parameters(), self.config.train.grad_clip)
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self.scheduler.step()
        if self.semi is not None:  # EMA teacher update
            self.semi.after_step(self)
        return float(loss.item()) if mean_loss is None else mean_loss

    def _agree(
        self,
        batch: PointBatch | None,
        failure: LidarsegError | None,
        loss: torch.Tensor | None = None,
        *,
        after_backward: bool = False,
    ) -> distributed.Consensus:
        """A step consensus; the weight is this rank's number of labelled points (the loss is their mean)."""
        weight = 0.0
        if failure is None and batch is not None:  # semi-supervised losses also cover unlabelled points
            weight = distributed.labelled_points(batch, self.labels.ignore_index) if self.semi is None else 1.0
        agreed = distributed.step_consensus(
            self.dist,
            step=self.state.step + 1,
            failure=failure,
            stop=self._stop.signum is not None,
            weight=weight,
            loss=0.0 if loss is None else float(loss.detach()),
        )
        if not after_backward:
            self._agreed_stop = agreed.stop
        return agreed

    def validate(self) -> SegMetrics | None:
        """Score the validation split and keep ``best.pt`` by mIoU."""
        if self.parts.val_set is None or len(self.parts.val_set) == 0:  # type: ignore[arg-type]
            return None
        shard = rank_shard(self.parts.val_set, self.dist.rank, self.dist.world_size)  # summed over ranks below
        confusion = confusion_over(
            self.model if self.semi is None else self.semi.eval_model(self.model),
            eval_loader(shard, batch_size=self.config.eval.batch_size),
            num_classes=self.labels.num_classes,
            ignore_index=self.labels.ignore_index,
            device=self.device,
            amp=self.amp,
            limits=self.config.eval,
        )
        confusion = reduce_confusion(confusion, self.dist)
        metrics = compute_metrics(confusion, self.labels.convention, self.labels.class_names)
        record = metrics.as_dict()
        self.state.last_metrics = record
        self._log({"type": "val", "step": self.state.step, "epoch": self.state.step / self.steps_per_epoch, **record})
        self._say(
            f"validation at step {self.state.step}: mIoU {metrics.miou * 100:.2f} "
            f"(present classes {metrics.miou_present * 100:.2f}), mAcc {metrics.macc * 100:.2f}, "
            f"aAcc {metrics.aacc * 100:.2f}"
        )
        improved = not math.isnan(metrics.miou) and metrics.miou > self.state.best_miou
        if improved:
            self.state.best_miou = metrics.miou
            self.state.best_step = self.state.step
        record = self.checkpoint_record()
        self._write(LAST, record)
        if improved:
            self._write(BEST, record, same_as=LAST)
        self._emit("validation")
        return metrics

    def _say(self, text: str) -> None:
        if self.console is not None and self.dist.is_main:
            self.console.print(text, highlight=False)

    def _due_validation(self, step: int, end_of_epoch: bool) -> bool:
        t = self.config.train
        if t.iterations is not None:
            return step % t.val_interval == 0
        return end_of_epoch and (step // self.steps_per_epoch) % t.val_interval == 0

    def run(self) -> dict[str, Any]:
        """Train to the end (or to an interrupt) and return the summary."""
        self.work_dir.mkdir(parents=True, exist_ok=True)
        started = time.perf_counter()
        if self.resume:
            self._restore()
        else:
            seed_everything(rank_seed(self.config.train.seed, self.dist.rank))  # augmentations differ per rank
            if self.dist.is_main:
                (self.work_dir / METRICS_LOG).unlink(missing_ok=True)
        # each rank's CPU thread count (--threads / OMP_NUM_THREADS / cores per rank), to tell slow runs apart
        threads = distributed.gather_to_main(self.dist, torch.get_num_threads(), "collecting the thread counts")
        if self.dist.is_main:
            record = {"preset": self.preset, "config": self.config.model_dump(mode="json"), "threads_per_rank": threads}
            (self.work_dir / CONFIG_FILE).write_text(json.dumps(record, indent=2) + "\n", encoding="utf-8")
        if self.dist.enabled:
            self._ddp = distributed.wrap(self.dist, self.model, self._step_loss, self.device)
        self._open_tensorboard()
        try:
            with self._stop.installed(), self._progress() as bar:
                self._loop(bar)
            distributed.barrier(self.dist, "at the end of training")
        finally:
            if self._tb is not None:
                self._tb.close()
        return self.summary(time.perf_counter() - started)

    def _loop(self, bar: Any) -> None:
        t = self.config.train
        validated_at = -1
        step_times: list[float] = []
        while self.state.step < self.total_steps:
            epoch, start = divmod(self.state.step, self.steps_per_epoch)
            batches = self.loader.epoch(epoch, start)
            for index in range(start, self.steps_per_epoch):
                tick = time.perf_counter()
                failure: LidarsegError | None = None
                try:
                    batch = next(batches)
                except StopIteration:
                    break
                except Exception as exc:
                    if self._stop.signum is not None and not self.dist.enabled:  # workers died with the Ctrl-C
                        self._interrupted()
                    if not (self.dist.enabled and isinstance(exc, LidarsegError)):
                        raise
                    batch, failure = None, exc  # reported to the other ranks at this step's consensus
                lr = float(self.optimizer.param_groups[0]["lr"])  # the LR this step uses
                loss = self.train_step(batch, failure)
                self.state.step += 1
                self.state.last_loss = loss
                step = self.state.step
                step_times = [*step_times[-49:], time.perf_counter() - tick]
                it_s = len(step_times) / sum(step_times)
                bar(step, loss, lr, it_s)
                if step % t.log_interval == 0 or step == self.total_steps:
                    record = {"type": "train", "step": step, "epoch": epoch, "loss": loss, "lr": lr, "it_s": it_s}
                    self._log({**record, **self._semi_terms()})
                self._emit("step")
                end_of_epoch = index == self.steps_per_epoch - 1
                if self._due_validation(step, end_of_epoch):
                    self.validate()
                    validated_at = step
                elif t.checkpoint_interval and step % t.checkpoint_interval == 0:
                    self.save(LAST)
                if self._agreed_stop if self.dist.enabled else self._stop.signum is not None:
                    self._interrupted()
                if step >= self.total_steps:
                    break
        if validated_at != self.state.step and self.validate() is None:
            self.save(LAST)

    def _semi_terms(self) -> dict[str, float]:
        return dict(self.semi.last_terms) if self.semi is not None else {}

    def _interrupted(self) -> None:
        path = self.save(LAST)
        raise TrainingInterrupted(self.state.step, path, int(self._stop.signum or signal.SIGINT))

    @contextlib.contextmanager
    def _progress(self) -> Iterator[Callable[[int, float, float, float], None]]:
        total = self.total_steps
        if not self.progress or self.console is None:
            yield lambda *a: None
            return
        if not self.console.is_terminal:  # CI logs: one plain line per log interval
            every = self.config.train.log_interval

            def line(step: int, loss: float, lr: float, it_s: float) -> None:
                if step % every == 0 or step == total:
                    eta = (total - step) / it_s if it_s > 0 else 0.0
                    self._say(f"step {step}/{total}  loss {loss:.4f}  lr {lr:.2e}  {it_s:.2f} it/s  ETA {eta:.0f}s")

            yield line
            return
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

        with Progress(
            TextColumn("train"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("loss {task.fields[loss]:.4f}  lr {task.fields[lr]:.2e}  {task.fields[its]:.2f} it/s"),
            TimeRemainingColumn(),
            console=self.console,
        ) as progress:
            task = progress.add_task("train", total=total, completed=self.state.step, loss=math.nan, lr=0.0, its=0.0)

            def update(step: int, loss: float, lr: float, it_s: float) -> None:
                progress.update(task, completed=step, loss=loss, lr=lr, its=it_s)

            yield update

    def summary(self, seconds: float) -> dict[str, Any]:
        """The ``lidarseg.train/1`` payload."""
        return {
            "work_dir": str(self.work_dir),
            "preset": self.preset,
            "steps": self.state.step,
            "total_steps": self.total_steps,
            "final_loss": self.state.last_loss,
            "best_miou": None if self.state.best_step is None else self.state.best_miou,
            "best_step": self.state.best_step,
            "last_val": self.state.last_metrics,
            "checkpoints": {n: str(self.work_dir / n) for n in self.state.checkpoints},
            "metrics_log": str(self.work_dir / METRICS_LOG),
            "device": str(self.device),
            "backend": self.backend_name,
            "amp": self.amp,
            "seed": self.config.train.seed,
            "seconds": seconds,
        }
