"""Segmentation models: the family registry, model creation and parameter counting.

Families are looked up by :func:`_families`, the one place that knows where they come from (today a
lazily imported dict of built-ins; later the ``lidarseg.models`` entry-point registry).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from lidarseg_cli.errors import ConfigError
from lidarseg_cli.models.api import MODEL_API_VERSION, ModelFamily

if TYPE_CHECKING:
    from torch import nn

__all__ = [
    "MODEL_API_VERSION",
    "ModelFamily",
    "count_parameters",
    "create_model",
    "get_family",
    "list_models",
]

_BUILTIN_FAMILIES: dict[str, str] = {
    "minkunet": "lidarseg_cli.models.minkunet:family",
}
"""Built-in families as ``name -> "module:attribute"``; imported only when first asked for."""


def _load(target: str) -> ModelFamily:
    module_name, _, attribute = target.partition(":")
    family = getattr(importlib.import_module(module_name), attribute)
    if not isinstance(family, ModelFamily):
        raise TypeError(f"{target} is not a ModelFamily")
    return family


def _families() -> dict[str, str]:
    """Every known family name and where its :class:`ModelFamily` lives (swap for the plugin registry)."""
    return dict(_BUILTIN_FAMILIES)


def get_family(name: str) -> ModelFamily:
    """The family called ``name``; raises :class:`ConfigError` listing the known families."""
    families = _families()
    if name not in families:
        valid = ", ".join(sorted(families))
        raise ConfigError(f"unknown model family {name!r}", hint=f"choose one of: {valid}")
    return _load(families[name])


def create_model(family_name: str, variant: str, *, num_classes: int, **options: Any) -> nn.Module:
    """Build ``family_name``'s ``variant`` (e.g. ``create_model("minkunet", "18-w16", num_classes=19)``)."""
    return get_family(family_name).create(variant, num_classes=num_classes, **options)


def list_models(family_name: str | None = None) -> list[str]:
    """Every model as ``"family/variant"``, in registration order, optionally of one family only."""
    names = [family_name] if family_name is not None else sorted(_families())
    return [f"{name}/{variant}" for name in names for variant in get_family(name).variant_names()]


def count_parameters(model: nn.Module) -> int:
    """Number of trainable parameters (BN affine included, running statistics not)."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
