"""Build a run's parts from its configuration: dataset facts, splits, the model and its backend.

This is the one place where the engine meets the model registry and the data module, so the
trainer and the commands stay testable with stand-ins (see :class:`RunParts`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import nn
from torch.utils.data import Dataset

from lidarseg_cli.config.schema import DatasetConfig, RunConfig


@dataclass(frozen=True)
class LabelSpace:
    """What the engine needs to know about a data set's labels."""

    name: str
    class_names: tuple[str, ...]
    ignore_index: int
    convention: str
    train_to_raw: tuple[int, ...] | None = None
    palette: tuple[tuple[int, int, int], ...] | None = None

    @property
    def num_classes(self) -> int:
        return len(self.class_names)

    def as_dict(self) -> dict[str, Any]:
        """JSON/weights-only-safe form, stored in checkpoints."""
        return {
            "name": self.name,
            "class_names": list(self.class_names),
            "ignore_index": self.ignore_index,
            "convention": self.convention,
            "train_to_raw": None if self.train_to_raw is None else list(self.train_to_raw),
            "palette": None if self.palette is None else [list(c) for c in self.palette],
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> LabelSpace:
        return cls(
            name=str(data["name"]),
            class_names=tuple(data["class_names"]),
            ignore_index=int(data["ignore_index"]),
            convention=str(data["convention"]),
            train_to_raw=None if data.get("train_to_raw") is None else tuple(int(v) for v in data["train_to_raw"]),
            palette=None if data.get("palette") is None else tuple(tuple(int(x) for x in c) for c in data["palette"]),
        )


@dataclass
class RunParts:
    """Everything the trainer needs besides the configuration (injectable for tests)."""

    model: nn.Module
    labels: LabelSpace
    train_set: Dataset[Any]
    val_set: Dataset[Any] | None
    semi: Any = None
    """The run's :class:`~lidarseg_cli.engine.semi.SemiSupervisor` when ``semi.*`` asks for one."""


def label_space(cfg: DatasetConfig) -> LabelSpace:
    """The label facts of the configured data set, from its plugin's ``DatasetInfo``."""
    from lidarseg_cli.plugins import PluginRegistry

    spec = PluginRegistry().load("datasets", cfg.name)
    info = spec.info
    palette = getattr(info, "palette", None)
    return LabelSpace(
        name=info.name,
        class_names=tuple(info.class_names),
        ignore_index=int(info.ignore_index),
        convention=str(info.miou_convention),
        train_to_raw=tuple(int(v) for v in info.train_to_raw) if info.train_to_raw is not None else None,
        palette=None if palette is None else tuple(tuple(int(x) for x in c[:3]) for c in palette),
    )


def ensure_data(cfg: DatasetConfig) -> None:
    """Generate the synthetic data set on first use, so a new user needs no separate step."""
    if cfg.name == "synthetic":
        from lidarseg_cli.datasets.synthetic import ensure_synthetic

        ensure_synthetic(cfg)


def build_split(cfg: DatasetConfig, split: str) -> Dataset[Any]:
    """The items of ``split`` (dicts of numpy arrays, see the data contract)."""
    from lidarseg_cli.data.loader import build_dataset

    return build_dataset(cfg, split)


def augmented(dataset: Dataset[Any], config: RunConfig) -> Dataset[Any]:
    """The training split behind the preset's augmentation pipeline (unchanged when there is none)."""
    if not config.augmentations:
        return dataset
    from lidarseg_cli.augmentations import build_augmented

    return build_augmented(dataset, config.augmentations)


def model_options(config: RunConfig, backend: Any | None) -> dict[str, Any]:
    """The family options: the preset's, plus voxel size, cap and backend for voxel models."""
    from lidarseg_cli.models import get_family

    options = dict(config.model.options)
    if get_family(config.model.family).representation == "voxel":
        options.setdefault("voxel_size", config.dataset.voxel_size)
        options.setdefault("max_voxels", config.dataset.max_voxels)
        if backend is not None:
            options["backend"] = backend
    return options


def build_model(config: RunConfig, num_classes: int, backend: Any | None) -> nn.Module:
    """The configured model for ``num_classes`` classes."""
    from lidarseg_cli.models import create_model

    return create_model(
        config.model.family, config.model.variant, num_classes=num_classes, **model_options(config, backend)
    )


def build_parts(config: RunConfig, backend: Any | None, *, with_val: bool = True) -> RunParts:
    """The real model and data of a run."""
    ensure_data(config.dataset)
    labels = label_space(config.dataset)
    torch.manual_seed(config.train.seed)  # model initialisation is part of the seeded run
    model = build_model(config, labels.num_classes, backend)
    train_split = build_split(config.dataset, "train")
    semi = None
    if config.semi.method != "none" or config.semi.labeled_fraction is not None:
        from lidarseg_cli.engine.semi import build_semi

        train_set, semi = build_semi(config, train_split)  # labelled subset; unlabelled rest without labels
    else:
        train_set = augmented(train_split, config)
    val_set = build_split(config.dataset, config.eval.split) if with_val else None
    return RunParts(model=model, labels=labels, train_set=train_set, val_set=val_set, semi=semi)
