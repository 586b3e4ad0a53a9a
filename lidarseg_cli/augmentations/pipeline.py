"""The training augmentation pipeline: registered transforms from a preset, applied in order.

Each preset entry (:class:`~lidarseg_cli.config.schema.AugmentationConfig`) names an entry point of
the ``lidarseg.augmentations`` group (built-ins register there like plugins), called with the
entry's ``params`` as keyword arguments to build the transform; ``name = "random_choice"`` picks one
of its ``choices`` by ``weights``. Every step is applied with probability ``p``, drawing from the
one RNG handed in (the loader worker's), so a seeded run is reproducible. A mixing step
(``mixes = True``) gets a second scan from ``draw(rng)``, called only when the step is applied.
numpy-only: no torch import.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from lidarseg_cli.augmentations.base import Scan
from lidarseg_cli.errors import ConfigError

RANDOM_CHOICE = "random_choice"

Draw = Callable[[np.random.Generator], Scan]
"""Returns a second scan of the same data set, drawn with the given RNG."""


@dataclass(frozen=True)
class Step:
    """One pipeline entry: a transform (or a random choice between sub-steps) applied with probability ``p``."""

    name: str
    p: float = 1.0
    transform: Callable[..., Any] | None = None
    choices: tuple[Step, ...] = ()
    weights: tuple[float, ...] = ()

    @property
    def mixes(self) -> bool:
        """True when applying this step may need a second scan."""
        if self.transform is not None:
            return bool(getattr(self.transform, "mixes", False))
        return any(c.mixes for c in self.choices)

    def apply(self, scan: Scan, rng: np.random.Generator, draw: Draw | None) -> Scan:
        """Apply with probability ``p`` (one ``rng.random()`` draw when ``p < 1``)."""
        if self.p < 1.0 and rng.random() >= self.p:
            return scan
        if self.transform is None:
            pick = int(rng.choice(len(self.choices), p=np.asarray(self.weights) / np.sum(self.weights)))
            return self.choices[pick].apply(scan, rng, draw)
        if getattr(self.transform, "mixes", False):
            if draw is None:
                raise ConfigError(
                    f"augmentation {self.name!r} mixes two scans but no second scan source was given",
                    hint="wrap the data set with lidarseg_cli.augmentations.build_augmented",
                )
            out = self.transform(*scan, rng, other=tuple(draw(rng)))
        else:
            out = self.transform(*scan, rng)
        return Scan(*out)


@dataclass(frozen=True)
class Pipeline:
    """An ordered list of steps; ``pipeline(scan, rng, draw)`` returns the augmented scan."""

    steps: tuple[Step, ...] = field(default_factory=tuple)

    @property
    def mixes(self) -> bool:
        return any(s.mixes for s in self.steps)

    def names(self) -> list[str]:
        return [s.name for s in self.steps]

    def __len__(self) -> int:
        return len(self.steps)

    def __call__(self, scan: Scan, rng: np.random.Generator, draw: Draw | None = None) -> Scan:
        for step in self.steps:
            scan = step.apply(scan, rng, draw)
        return scan


def _accepts(factory: Callable[..., Any], name: str) -> bool:
    try:
        params = inspect.signature(factory).parameters
    except (TypeError, ValueError):
        return False
    return name in params


def build_transform(
    name: str, params: Mapping[str, Any], *, dataset: str | None = None, registry: Any | None = None
) -> Callable[..., Any]:
    """Load the ``lidarseg.augmentations`` entry point ``name`` and build it from ``params``.

    A factory with a ``dataset`` parameter gets the data set's name unless ``params`` sets it, so
    sensor-dependent defaults (pitch range, classes, range image size) follow the preset's data set.
    """
    from lidarseg_cli.plugins import PluginRegistry

    registry = registry or PluginRegistry()
    factory = registry.load("augmentations", name)
    kwargs = dict(params)
    if dataset is not None and "dataset" not in kwargs and _accepts(factory, "dataset"):
        kwargs["dataset"] = dataset
    try:
        transform = factory(**kwargs)
    except TypeError as exc:
        raise ConfigError(
            f"augmentation {name!r}: bad params {sorted(kwargs)}: {exc}", hint="see docs/augmentations.md"
        ) from exc
    except ValueError as exc:
        raise ConfigError(f"augmentation {name!r}: {exc}", hint="see docs/augmentations.md") from exc
    if not callable(transform):
        raise ConfigError(f"augmentation {name!r} did not build a callable transform ({type(transform).__name__})")
    return transform


def _step(cfg: Any, dataset: str | None, registry: Any) -> Step:
    from lidarseg_cli.config.schema import AugmentationConfig

    if not isinstance(cfg, AugmentationConfig):
        cfg = AugmentationConfig.model_validate(cfg)
    if cfg.name == RANDOM_CHOICE:
        if not cfg.choices:
            raise ConfigError("augmentation 'random_choice' needs at least one entry in choices")
        weights = tuple(float(w) for w in cfg.weights) if cfg.weights else (1.0,) * len(cfg.choices)
        if sum(weights) <= 0:
            raise ConfigError("augmentation 'random_choice' weights must not all be zero")
        choices = tuple(_step(c, dataset, registry) for c in cfg.choices)
        return Step(RANDOM_CHOICE, float(cfg.p), None, choices, weights)
    return Step(cfg.name, float(cfg.p), build_transform(cfg.name, cfg.params, dataset=dataset, registry=registry))


def build_pipeline(configs: Sequence[Any], *, dataset: str | None = None, registry: Any | None = None) -> Pipeline:
    """A :class:`Pipeline` from ``RunConfig.augmentations`` (``AugmentationConfig`` objects or plain dicts).

    ``dataset`` is the data set's name (``DatasetInfo.name``), used for sensor-dependent defaults.
    """
    from lidarseg_cli.plugins import PluginRegistry

    registry = registry or PluginRegistry()
    return Pipeline(tuple(_step(c, dataset, registry) for c in configs))
