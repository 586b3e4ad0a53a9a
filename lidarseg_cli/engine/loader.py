"""Resumable, deterministic data order for training and a plain in-order loader for evaluation.

Both wrap the data module's :func:`~lidarseg_cli.data.loader.make_loader`. The order of epoch ``e``
is a permutation drawn from a generator seeded with ``(seed, e)`` only, so a run resumed at step
``s`` recomputes it and skips the first ``s mod steps_per_epoch`` batches without reading them. The
loader's own generator (worker seeds) is reseeded per epoch the same way, and creating an iterator
never consumes the global torch RNG (which the model may use, e.g. for voxel caps, and which
checkpoints restore). The main-process augmentation RNG (:func:`~lidarseg_cli.data.loader.worker_rng`)
is saved and restored by the trainer.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any

import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from lidarseg_cli.data.batch import PointBatch
from lidarseg_cli.errors import DataError


def epoch_seed(seed: int, epoch: int) -> int:
    """The seed of epoch ``epoch``'s data order (and of its loader generator)."""
    return (int(seed) * 1_000_003 + int(epoch) * 7_919 + 17) % (2**63 - 1)


class ResumableSampler(Sampler[int]):
    """Per-epoch shuffled (or in-order) indices that can start at any batch of the epoch."""

    def __init__(self, size: int, batch_size: int, *, seed: int, shuffle: bool) -> None:
        self.size = size
        self.batch_size = batch_size
        self.seed = seed
        self.shuffle = shuffle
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

    def __iter__(self) -> Iterator[int]:
        return iter(self.order(self.epoch)[self.start_batch * self.batch_size :])

    def __len__(self) -> int:
        return max(0, self.size - self.start_batch * self.batch_size)


def steps_per_epoch(size: int, batch_size: int) -> int:
    """Batches per epoch (the last one may be smaller)."""
    return math.ceil(size / batch_size)


class TrainLoader:
    """Batches of :class:`PointBatch` whose epoch order and start batch are set explicitly."""

    def __init__(self, dataset: Dataset[Any], *, batch_size: int, seed: int, num_workers: int = 0) -> None:
        from lidarseg_cli.data.loader import make_loader

        self.size = len(dataset)  # type: ignore[arg-type]
        if self.size == 0:
            raise DataError("the training split has no scans", hint="check dataset.root and dataset.splits")
        self.batch_size = batch_size
        self.seed = seed
        self.sampler = ResumableSampler(self.size, batch_size, seed=seed, shuffle=True)
        self.loader = make_loader(
            dataset, batch_size=batch_size, shuffle=False, seed=seed, num_workers=num_workers, sampler=self.sampler
        )

    def __len__(self) -> int:
        return steps_per_epoch(self.size, self.batch_size)

    def epoch(self, epoch: int, start_batch: int = 0) -> Iterator[PointBatch]:
        """The batches of ``epoch`` from ``start_batch`` on."""
        self.sampler.set_epoch(epoch, start_batch)
        if self.loader.generator is not None:
            self.loader.generator.manual_seed(epoch_seed(self.seed, epoch))
        return iter(self.loader)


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
