"""Distributed data-parallel training: torchrun's environment, consensus, SyncBatchNorm, the launcher.

One process per GPU (or per CPU slot), started by ``torchrun`` (any node count, its standard
rendezvous options) or by ``lidarseg train --nproc N`` (one machine, :func:`launch`). Each process
reads the torchrun environment (``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``, ``LOCAL_WORLD_SIZE``,
``MASTER_ADDR``, ``MASTER_PORT``) into a :class:`DistContext` and joins the process group: NCCL on
CUDA, gloo on CPU, with a timeout (``--dist-timeout``, ``LIDARSEG_DIST_TIMEOUT``) so that nothing
waits forever.

Equivalence with one process: step ``k`` of an epoch uses the same global batch of
``world_size × batch_size`` scans as a single process with that batch size would (rank ``r`` gets
the ``r``-th slice, see :class:`~lidarseg_cli.engine.loader.ResumableSampler`); every rank's loss is
weighted by its share of the labelled points, so the averaged gradient is the gradient of the
global per-point mean; with ``train.sync_bn`` batch statistics are computed over all ranks.

Failure handling: every step starts with one small all-reduce (:func:`step_consensus`) carrying a
"this rank failed" flag, the stop request of Ctrl-C/SIGTERM and the loss weights. A rank whose
batch or loss failed (e.g. an empty scan) reports it there, so every rank stops at the same step
with one line naming the failing rank. A rank that died or hangs makes the collectives of the
others fail (connection closed) or time out; :func:`translated` turns that into a one-line
:class:`~lidarseg_cli.errors.DistributedError` (exit code 7).

Teardown: a rank that joined a group and gave :func:`shutdown` its exit status ends with
``os._exit`` at its last ``atexit`` step instead of the interpreter's finalization, during which a
gloo worker thread still releasing a collective's tensors would abort the process (see
:func:`shutdown`). Threads: ranks on one machine share its cores (:func:`resolve_threads`).
"""

from __future__ import annotations

import atexit
import contextlib
import datetime
import logging
import multiprocessing
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist
from torch import nn

from lidarseg_cli.errors import DistributedError, ExitCode, LidarsegError, UsageError

TIMEOUT_ENV = "LIDARSEG_DIST_TIMEOUT"
"""Seconds a collective may wait for the other ranks (default :data:`DEFAULT_TIMEOUT`)."""

LAUNCHER_ENV = "LIDARSEG_LAUNCHER_NPROC"
"""Set by :func:`launch` in its workers (the resume command then uses ``--nproc``)."""

DEFAULT_TIMEOUT = 1800.0


@dataclass(frozen=True)
class DistContext:
    """Where this process stands in a distributed run (a single process: the defaults)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    local_world_size: int = 1
    timeout_s: float = DEFAULT_TIMEOUT
    launcher_nproc: int | None = None

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        """Rank 0 alone writes checkpoints, logs, metrics and progress."""
        return self.rank == 0

    @property
    def nnodes(self) -> int:
        return max(1, self.world_size // max(1, self.local_world_size))


SINGLE = DistContext()


def _env_int(name: str, default: int) -> int:
    text = os.environ.get(name)
    if text is None or text == "":
        return default
    try:
        return int(text)
    except ValueError:
        raise UsageError(f"environment variable {name}={text!r} is not an integer") from None


def default_timeout() -> float:
    """``LIDARSEG_DIST_TIMEOUT`` seconds, else :data:`DEFAULT_TIMEOUT`."""
    text = os.environ.get(TIMEOUT_ENV)
    if not text:
        return DEFAULT_TIMEOUT
    try:
        value = float(text)
    except ValueError:
        raise UsageError(f"{TIMEOUT_ENV}={text!r} is not a number of seconds") from None
    if not value > 0:
        raise UsageError(f"{TIMEOUT_ENV} must be positive, got {text}")
    return value


def context_from_env(timeout_s: float | None = None) -> DistContext:
    """The torchrun environment of this process (a single process when ``WORLD_SIZE`` is unset or 1)."""
    world = _env_int("WORLD_SIZE", 1)
    rank = _env_int("RANK", 0)
    if world < 1 or not 0 <= rank < world:
        raise UsageError(f"inconsistent torchrun environment: RANK={rank}, WORLD_SIZE={world}")
    launcher = os.environ.get(LAUNCHER_ENV)
    return DistContext(
        rank=rank,
        world_size=world,
        local_rank=_env_int("LOCAL_RANK", 0),
        local_world_size=_env_int("LOCAL_WORLD_SIZE", world),
        timeout_s=default_timeout() if timeout_s is None else float(timeout_s),
        launcher_nproc=int(launcher) if launcher and launcher.isdigit() else None,
    )


THREADS_ENV = "OMP_NUM_THREADS"
"""The thread count the user (or torchrun) chose for every process; PyTorch and OpenMP follow it."""


def cpu_cores() -> int:
    """The CPU cores this process may run on (its affinity mask, else the machine's count)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def resolve_threads(threads: int | None, processes: int, cores: int | None = None) -> int | None:
    """The CPU threads of each of ``processes`` processes on this machine; ``None``: PyTorch's own default.

    ``--threads`` wins; then ``OMP_NUM_THREADS`` (``None``: PyTorch already follows it); else several
    ranks on one machine share its cores, ``max(1, cores // processes)`` each (torchrun sets one
    thread per rank) instead of each taking every core, which oversubscribes the machine.
    """
    if threads is not None:
        if threads < 1:
            raise UsageError(f"--threads must be at least 1, got {threads}")
        return threads
    if os.environ.get(THREADS_ENV, "").strip() or processes <= 1:
        return None
    return max(1, (cpu_cores() if cores is None else cores) // processes)


def apply_threads(ctx: DistContext, threads: int | None) -> int:
    """Set this process's torch thread count by :func:`resolve_threads`; returns the count in effect."""
    wanted = resolve_threads(threads, ctx.local_world_size if ctx.enabled else 1)
    if wanted is not None and wanted != torch.get_num_threads():
        torch.set_num_threads(wanted)
    return torch.get_num_threads()


def rank_device(ctx: DistContext, device: torch.device) -> torch.device:
    """On CUDA each local rank gets its own GPU (``cuda:LOCAL_RANK``)."""
    if device.type != "cuda" or not ctx.enabled:
        return device
    if ctx.local_rank >= torch.cuda.device_count():
        raise UsageError(
            f"local rank {ctx.local_rank} has no GPU: {torch.cuda.device_count()} CUDA device(s) visible",
            hint="start at most one process per GPU (--nproc-per-node / --nproc)",
        )
    return torch.device("cuda", ctx.local_rank)


def _first_line(exc: BaseException) -> str:
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    return (lines[0] if lines else type(exc).__name__)[:300]


@contextlib.contextmanager
def translated(ctx: DistContext, what: str) -> Iterator[None]:
    """Turn a failed or timed-out collective into a one-line :class:`DistributedError`."""
    try:
        yield
    except LidarsegError:
        raise
    except (RuntimeError, ValueError, OSError) as exc:
        text = _first_line(exc)
        if "timed out" in text.lower() or "timeout" in text.lower():
            message = f"rank {ctx.rank}: timed out after {ctx.timeout_s:g}s {what}; another rank hangs or diverged"
        else:
            message = f"rank {ctx.rank}: lost the other ranks {what} ({text})"
        raise DistributedError(
            message, hint=f"see the other ranks' errors above; the timeout is --dist-timeout / {TIMEOUT_ENV}"
        ) from exc


def init(ctx: DistContext, device: torch.device) -> None:
    """Join the process group of ``ctx``: NCCL for CUDA devices, gloo otherwise."""
    if not ctx.enabled or dist.is_initialized():
        return
    if not dist.is_available():
        raise UsageError("this PyTorch build has no torch.distributed support")
    backend = "nccl" if device.type == "cuda" else "gloo"
    kwargs: dict[str, Any] = {}
    if device.type == "cuda":
        torch.cuda.set_device(device)
        kwargs["device_id"] = device
    atexit.unregister(_leave)
    atexit.register(_leave)  # runs after the exit steps registered later (LIFO), before those of earlier imports
    with translated(ctx, "while joining the process group"):
        dist.init_process_group(
            backend,
            rank=ctx.rank,
            world_size=ctx.world_size,
            timeout=datetime.timedelta(seconds=ctx.timeout_s),
            **kwargs,
        )


_leave_with: int | None = None
"""The exit status :func:`shutdown` was given: the process ends with it at its last exit step."""


def shutdown(exit_status: int | None = None) -> None:
    """Leave the process group (a no-op when none was joined); with ``exit_status``, skip Python's teardown.

    gloo's worker threads outlive ``destroy_process_group`` (DistributedDataParallel keeps the group)
    and release each collective's tensors only after the caller has its result; releasing a tensor
    that Python already dropped takes the GIL. Once the interpreter is finalizing, Python 3.11 ends
    such a thread with ``pthread_exit``, whose unwinding through gloo's ``noexcept`` destructors calls
    ``std::terminate`` ("terminate called without an active exception"): SIGABRT, exit 134, after the
    rank had reported its error. So a rank that has joined a group and says how it exits ends at
    its last ``atexit`` step with ``os._exit(exit_status)``, after its output is flushed and its
    children stopped, without running the interpreter's finalization at all.
    """
    global _leave_with
    if not (dist.is_available() and dist.is_initialized()):
        return
    with contextlib.suppress(Exception):
        dist.destroy_process_group()
    if exit_status is not None:
        _leave_with = int(exit_status)


def _leave() -> None:
    """The ``atexit`` step registered by :func:`init`: end with :func:`shutdown`'s status, if it was given."""
    if _leave_with is None:
        return
    logging.shutdown()  # the atexit steps registered before init() (logging, multiprocessing) do not run
    for child in multiprocessing.active_children():
        if child.daemon:  # e.g. data loader workers, as multiprocessing's own exit step does
            child.terminate()
    for child in multiprocessing.active_children():
        child.join(timeout=5)
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    os._exit(_leave_with)


def _comm_device() -> torch.device:
    if dist.get_backend() == "nccl":
        return torch.device("cuda", torch.cuda.current_device())
    return torch.device("cpu")


def agree_setup(ctx: DistContext, failure: LidarsegError | None, fingerprint: Any) -> None:
    """Every rank reports its setup; all stop with one line if one failed or the ranks differ."""
    if not ctx.enabled:
        if failure is not None:
            raise failure
        return
    reports: list[Any] = [None] * ctx.world_size
    mine = (None if failure is None else (type(failure).__name__, failure.one_line()), fingerprint)
    with translated(ctx, "while comparing the ranks' setup"):
        dist.all_gather_object(reports, mine)
    if failure is not None:
        raise failure
    for rank, (error, _) in enumerate(reports):
        if error is not None:
            raise DistributedError(f"rank {rank} failed to start: {error[1]}", hint="fix the error of that rank")
    for rank, (_, other) in enumerate(reports):
        if other != fingerprint:
            raise DistributedError(
                f"rank {rank} has another configuration than rank {ctx.rank} ({other!r} vs {fingerprint!r})",
                hint="start every rank with the same command line, preset and data",
            )


@dataclass
class Consensus:
    """What all ranks agreed on at the start of a step."""

    stop: bool
    weight_share: float
    """This rank's loss multiplier: ``world_size × own weight / total weight``."""
    total_weight: float
    mean_loss: float
    """The loss of the whole global batch (the weighted mean of the ranks' losses)."""


def step_consensus(
    ctx: DistContext, *, step: int, failure: LidarsegError | None, stop: bool, weight: float, loss: float
) -> Consensus:
    """One all-reduce per step: the failure flag, the stop request, the loss weights and losses.

    Raises on every rank when one failed: the failing rank its own error, the others a
    :class:`DistributedError` naming it.
    """
    local = [float(failure is not None), float(stop), float(weight), float(weight) * float(loss)]
    flags = torch.tensor(local, dtype=torch.float64)
    flags = flags.to(_comm_device())
    with translated(ctx, f"at step {step}"):
        dist.all_reduce(flags)
    failed, stops, total, loss_sum = (float(v) for v in flags.cpu().tolist())
    if failed > 0:
        reports: list[Any] = [None] * ctx.world_size
        with translated(ctx, f"collecting the failure of step {step}"):
            dist.all_gather_object(reports, None if failure is None else failure.one_line())
        if failure is not None:
            raise failure
        rank = next(r for r, text in enumerate(reports) if text is not None)
        raise DistributedError(f"rank {rank} failed at step {step}: {reports[rank]}", hint="see that rank's error")
    share = ctx.world_size * float(weight) / total if total > 0 else 1.0
    return Consensus(
        stop=stops > 0, weight_share=share, total_weight=total, mean_loss=loss_sum / total if total else 0.0
    )


def all_reduce_sum(ctx: DistContext, values: torch.Tensor, what: str) -> torch.Tensor:
    """The elementwise sum of ``values`` over all ranks (returned on the tensor's device)."""
    if not ctx.enabled:
        return values
    buffer = values.to(_comm_device()).clone()
    with translated(ctx, what):
        dist.all_reduce(buffer)
    return buffer.to(values.device)


def gather_to_main(ctx: DistContext, obj: Any, what: str) -> list[Any] | None:
    """Every rank's ``obj`` on rank 0 (``None`` elsewhere)."""
    if not ctx.enabled:
        return [obj]
    out: list[Any] | None = [None] * ctx.world_size if ctx.is_main else None
    with translated(ctx, what):
        dist.gather_object(obj, out, dst=0)
    return out


def broadcast_from_main(ctx: DistContext, obj: Any, what: str) -> Any:
    """Rank 0's ``obj`` on every rank."""
    if not ctx.enabled:
        return obj
    box = [obj if ctx.is_main else None]
    with translated(ctx, what):
        dist.broadcast_object_list(box, src=0)
    return box[0]


def barrier(ctx: DistContext, what: str) -> None:
    """Wait for all ranks; gloo's monitored barrier names a rank that does not arrive."""
    if not ctx.enabled:
        return
    with translated(ctx, what):
        if dist.get_backend() == "gloo":
            dist.monitored_barrier(timeout=datetime.timedelta(seconds=ctx.timeout_s))
        else:
            dist.barrier()


def labelled_points(batch: Any, ignore_index: int) -> float:
    """The loss weight of a batch: its number of labelled points (1 when it has no labels)."""
    labels = getattr(batch, "labels", None)
    if labels is None:
        return 1.0
    return float(int((labels != ignore_index).sum()))


# -- SyncBatchNorm (CPU and CUDA) ------------------------------------------------------------------
class _AllReduceSum(torch.autograd.Function):
    """Differentiable sum over ranks: the gradient of a sum is the sum of the ranks' gradients."""

    @staticmethod
    def forward(ctx: Any, tensor: torch.Tensor) -> torch.Tensor:
        out = tensor.clone()
        dist.all_reduce(out)
        return out

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> torch.Tensor:
        out = grad.clone()
        dist.all_reduce(out)
        return out


class SyncBatchNorm(nn.modules.batchnorm._BatchNorm):
    """Batch norm whose training statistics are computed over every rank's batch.

    Two differentiable all-reduces per call (sum and count, then the centred sum of squares), so
    gradients flow through the global statistics exactly as in one large batch. Works with gloo
    on CPU (``torch.nn.SyncBatchNorm`` is CUDA-only). Same parameters and buffers as the module
    it replaces, so checkpoints load into models without it.
    """

    def _check_input_dim(self, input: torch.Tensor) -> None:
        if input.dim() < 2:
            raise ValueError(f"expected at least 2-D input (got {input.dim()}-D)")

    def forward(self, input: torch.Tensor) -> torch.Tensor:
        if not (self.training and dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1):
            return super().forward(input)
        channels = input.shape[1]
        x = input.transpose(0, 1).reshape(channels, -1)  # [C, M]
        x32 = x.float()
        count = torch.full((1,), float(x.shape[1]), dtype=torch.float32, device=x.device)
        first = _AllReduceSum.apply(torch.cat([x32.sum(dim=1), count]))
        total = first[-1].detach()
        if float(total) < 2:
            raise ValueError("SyncBatchNorm needs more than one value per channel over all ranks")
        mean = first[:-1] / total
        var = _AllReduceSum.apply(((x32 - mean[:, None]) ** 2).sum(dim=1)) / total
        if self.track_running_stats and self.running_mean is not None and self.running_var is not None:
            with torch.no_grad():
                self.num_batches_tracked.add_(1)  # type: ignore[union-attr,operator]
                momentum = 1.0 / float(self.num_batches_tracked) if self.momentum is None else float(self.momentum)
                unbiased = var * (total / (total - 1))
                self.running_mean.mul_(1 - momentum).add_(mean.detach().to(self.running_mean.dtype), alpha=momentum)
                self.running_var.mul_(1 - momentum).add_(unbiased.detach().to(self.running_var.dtype), alpha=momentum)
        y = (x32 - mean[:, None]) * torch.rsqrt(var[:, None] + self.eps)
        if self.affine:
            y = y * self.weight[:, None] + self.bias[:, None]
        shape = (channels, input.shape[0], *input.shape[2:])
        return y.to(input.dtype).reshape(shape).transpose(0, 1)


class SparseSyncBatchNorm(SyncBatchNorm):
    """:class:`SyncBatchNorm` over the features of a sparse tensor (replaces ``backends.nn.BatchNorm``)."""

    def forward(self, x: Any) -> Any:  # type: ignore[override]
        return x.replace(super().forward(x.feats))


def convert_sync_batchnorm(module: nn.Module) -> nn.Module:
    """Replace every batch norm of ``module`` with its synchronised version (sharing the parameters)."""
    from lidarseg_cli.backends.nn import BatchNorm as SparseBatchNorm

    if isinstance(module, nn.modules.batchnorm._BatchNorm) and not isinstance(module, SyncBatchNorm):
        cls = SparseSyncBatchNorm if isinstance(module, SparseBatchNorm) else SyncBatchNorm
        new = cls(module.num_features, module.eps, module.momentum, module.affine, module.track_running_stats)
        if module.affine:
            new.weight = module.weight
            new.bias = module.bias
        new.running_mean = module.running_mean
        new.running_var = module.running_var
        new.num_batches_tracked = module.num_batches_tracked
        new.train(module.training)
        return new
    for name, child in module.named_children():
        replacement = convert_sync_batchnorm(child)
        if replacement is not child:
            setattr(module, name, replacement)
    return module


class _LossModule(nn.Module):
    """Holds the model so that DistributedDataParallel sees its parameters; forward = the step's loss."""

    def __init__(self, model: nn.Module, loss: Callable[[Any], torch.Tensor]) -> None:
        super().__init__()
        self.model = model
        self._loss = loss

    def forward(self, batch: Any) -> torch.Tensor:
        return self._loss(batch)


def wrap(ctx: DistContext, model: nn.Module, loss: Callable[[Any], torch.Tensor], device: torch.device) -> nn.Module:
    """``DistributedDataParallel`` around ``loss(batch)``; it broadcasts rank 0's weights on creation."""
    from torch.nn.parallel import DistributedDataParallel

    from lidarseg_cli.models.api import capabilities_of

    with translated(ctx, "while synchronising the initial weights"):
        return DistributedDataParallel(
            _LossModule(model, loss),
            device_ids=None,  # the batch is moved by the trainer; the model lives on one device
            # a model whose loss leaves parameters unused on some steps declares it in its capabilities
            find_unused_parameters=capabilities_of(model).ddp_unused_parameters,
        )


# -- the one-machine launcher ----------------------------------------------------------------------
def free_port() -> int:
    """A TCP port that is free on this machine right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def exit_status(codes: list[int | None], order: list[int]) -> int:
    """The launcher's exit code: 0, 130 if interrupted, else the first failing rank's root cause.

    ``order`` lists ranks in the order they exited; a rank killed by signal ``s`` counts as
    ``128 + s``; a rank that only reports another rank's failure (exit 7) is a last resort.
    """
    done = [c if c is not None else 1 for c in codes]
    if all(c == 0 for c in done):
        return 0
    if all(c in (0, int(ExitCode.INTERRUPTED)) for c in done):
        return int(ExitCode.INTERRUPTED)
    failing = [r for r in order if done[r] not in (0, int(ExitCode.INTERRUPTED))]
    as_code = [128 - done[r] if done[r] < 0 else done[r] for r in failing]
    for code in as_code:
        if code != int(ExitCode.DISTRIBUTED):
            return code
    return as_code[0] if as_code else 1


def launch(nproc: int, command: list[str], *, grace_s: float | None = None, threads: int | None = None) -> int:
    """Run ``command`` as ``nproc`` ranks on this machine (torchrun's environment) and supervise them.

    Each rank gets ``OMP_NUM_THREADS`` = ``threads``, else the caller's ``OMP_NUM_THREADS``, else
    ``max(1, cores // nproc)`` (:func:`resolve_threads`), so that the ranks share the cores.

    The workers run in their own session: Ctrl-C and SIGTERM reach the launcher, which forwards
    each signal once to every worker (so a first Ctrl-C saves, a second aborts, as in a single
    process). When a rank fails, the others get ``grace_s`` seconds (default: the distributed
    timeout + 30 s) to notice and exit on their own, then are terminated. Returns :func:`exit_status`.
    """
    if nproc < 1:
        raise UsageError(f"--nproc must be at least 1, got {nproc}")
    timeout = default_timeout()
    grace = timeout + 30.0 if grace_s is None else grace_s
    port = free_port()
    per_rank = resolve_threads(threads, nproc)
    env = {
        **os.environ,
        **({THREADS_ENV: str(per_rank)} if per_rank is not None else {}),
        "MASTER_ADDR": "127.0.0.1",
        "MASTER_PORT": str(port),
        "WORLD_SIZE": str(nproc),
        "LOCAL_WORLD_SIZE": str(nproc),
        "GROUP_RANK": "0",
        "NODE_RANK": "0",
        LAUNCHER_ENV: str(nproc),
    }
    procs = [
        subprocess.Popen(command, env={**env, "RANK": str(r), "LOCAL_RANK": str(r)}, start_new_session=True)
        for r in range(nproc)
    ]

    def forward(signum: int, frame: Any) -> None:
        for p in procs:
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    p.send_signal(signum)

    handled = (signal.SIGINT, signal.SIGTERM)
    previous = {s: signal.signal(s, forward) for s in handled}
    order: list[int] = []
    first_failure: float | None = None
    try:
        while len(order) < nproc:
            for r, p in enumerate(procs):
                if r not in order and p.poll() is not None:
                    order.append(r)
                    if p.returncode < 0:
                        name = signal.Signals(-p.returncode).name
                        sys.stderr.write(f"lidarseg: error: rank {r} was killed by {name}\n")
                    if p.returncode not in (0, int(ExitCode.INTERRUPTED)) and first_failure is None:
                        first_failure = time.monotonic()
            if first_failure is not None and time.monotonic() - first_failure > grace:
                for r, p in enumerate(procs):
                    if p.poll() is None:
                        sys.stderr.write(f"lidarseg: error: rank {r} did not exit after rank failure; stopping it\n")
                        p.kill()
            time.sleep(0.05)
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    return exit_status([p.returncode for p in procs], order)
