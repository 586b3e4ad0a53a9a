"""Resumable, deterministic data order for training and a plain in-order loader for evaluation.

Both wrap the data module's :func:`~lidarseg_cli.data.loader.make_loader`. The order of epoch ``e``
is a permutation drawn from a generator seeded with ``(seed, e)`` only, so a run resumed at step
``s`` recomputes it and skips the first ``s mod steps_per_epoch`` batches without reading them. The
loader's own generator (worker seeds) is reseeded per epoch the same way, and creating an iterator
never consumes the global torch RNG (which the model may use, e.g. for voxel caps, and which
checkpoints restore). The main-process augmentation RNG (:func:`~lidarseg_cli.data.loader.worker_rng`)
is saved and restored by the trainer.

Distributed runs (``world_size > 1``): every rank computes the same epoch order; step ``k`` takes
the ``k``-th slice of ``world_size × batch_size`` indices and rank ``r`` gets its ``r``-th part, so a
step covers the same scans as a single process with ``world_size × batch_size`` would. The order is
padded by wrapping around to whole steps, so every rank runs the same number of steps. Worker and
augmentation RNGs are seeded per rank (:func:`rank_seed`; rank 0 keeps the run's seed).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any

import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from lidarseg_cli.data.batch import PointBatch
from lidarseg_cli.errors import DataError


def rank_seed(seed: int, rank: int) -> int:
    """The augmentation/RNG seed of a rank (rank 0 keeps ``seed``: one process = a single-process run)."""
    return int(seed) if rank == 0 else (int(seed) * 1_000_003 + 7_919 * int(rank) + 1) % (2**31 - 1)


def epoch_seed(seed: int, epoch: int) -> int:
    """The seed of epoch ``epoch``'s data order (and of its loader generator)."""
    return (int(seed) * 1_000_003 + int(epoch) * 7_919 + 17) % (2**63 - 1)


class ResumableSampler(Sampler[int]):
    """Per-epoch shuffled (or in-order) indices that can start at any batch of the epoch."""

    def __init__(
        self, size: int, batch_size: int, *, seed: int, shuffle: bool, rank: int = 0, world_size: int = 1
    ) -> None:
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} outside world size {world_size}")
        self.size = size
        self.batch_size = batch_size
        self.seed = seed
        self.shuffle = shuffle
        self.rank = rank
        self.world_size = world_size
        self.epoch = 0
        self.start_batch = 0

    def set_epoch(self, epoch: int, start_batch: int = 0) -> None:
        """Select the epoch's order and the first batch to yield."""
        self.epoch = epoch
        self.start_batch = start_batch

    def order(self, epoch: int) -> list[int]:
        """All indices of ``epoch`` in their order."""
        if not self.shuffle:
            return list(range(self.size))
        gen = torch.Generator().manual_seed(epoch_seed(self.seed, epoch))
        return torch.randperm(self.size, generator=gen).tolist()

    def rank_order(self, epoch: int) -> list[int]:
        """This rank's indices of ``epoch``: its slice of every step's global batch."""
        order = self.order(epoch)
        if self.world_size == 1:
            return order
        per_step = self.batch_size * self.world_size
        steps = steps_per_epoch(self.size, per_step)
        padded = (order * math.ceil(steps * per_step / max(1, len(order))))[: steps * per_step]
        first = self.rank * self.batch_size
        return [i for s in range(steps) for i in padded[s * per_step + first : s * per_step + first + self.batch_size]]

    def __iter__(self) -> Iterator[int]:
        return iter(self.rank_order(self.epoch)[self.start_batch * self.batch_size :])

    def __len__(self) -> int:
        if self.world_size > 1:
            return len(self.rank_order(self.epoch)) - self.start_batch * self.batch_size
        return max(0, self.size - self.start_batch * self.batch_size)


def steps_per_epoch(size: int, batch_size: int) -> int:
    """Batches per epoch (the last one may be smaller)."""
    return math.ceil(size / batch_size)


class TrainLoader:
    """Batches of :class:`PointBatch` whose epoch order and start batch are set explicitly."""

    def __init__(
        self,
        dataset: Dataset[Any],
        *,
        batch_size: int,
        seed: int,
        num_workers: int = 0,
        rank: int = 0,
        world_size: int = 1,
    ) -> None:
        from lidarseg_cli.data.loader import make_loader

        self.size = len(dataset)  # type: ignore[arg-type]
        if self.size == 0:
            raise DataError("the training split has no scans", hint="check dataset.root and dataset.splits")
        self.batch_size = batch_size
        self.seed = seed
        self.world_size = world_size
        self.rng_seed = rank_seed(seed, rank)  # worker and augmentation streams differ per rank
        self.sampler = ResumableSampler(
            self.size, batch_size, seed=seed, shuffle=True, rank=rank, world_size=world_size
        )
        self.loader = make_loader(
            dataset,
            batch_size=batch_size,
            shuffle=False,
            seed=self.rng_seed,
            num_workers=num_workers,
            sampler=self.sampler,
        )

    def __len__(self) -> int:
        return steps_per_epoch(self.size, self.batch_size * self.world_size)

    def epoch(self, epoch: int, start_batch: int = 0) -> Iterator[PointBatch]:
        """The batches of ``epoch`` from ``start_batch`` on."""
        self.sampler.set_epoch(epoch, start_batch)
        if self.loader.generator is not None:
            self.loader.generator.manual_seed(epoch_seed(self.rng_seed, epoch))
        return iter(self.loader)


def rank_shard(dataset: Dataset[Any], rank: int, world_size: int) -> Dataset[Any]:
    """Every ``world_size``-th scan from ``rank`` on (evaluation: each scan on exactly one rank)."""
    if world_size == 1:
        return dataset
    from torch.utils.data import Subset

    return Subset(dataset, range(rank, len(dataset), world_size))  # type: ignore[arg-type]


def eval_loader(dataset: Dataset[Any], *, batch_size: int = 1, num_workers: int = 0) -> DataLoader[Any]:
    """Every scan once, in order, without touching the global RNG.

    Not :func:`make_loader`: that reseeds the main-process augmentation RNG, which would change
    the training stream whenever a validation runs in between.
    """
    from lidarseg_cli.data.batch import collate

    return DataLoader(
        dataset,
        batch_size=batch_size,
        shuffle=False,
        num_workers=num_workers,
        collate_fn=collate,
        generator=torch.Generator().manual_seed(0),
    )
