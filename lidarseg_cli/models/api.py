"""The model-family interface shared by built-in models and plugins (torch-free at import time).

A *family* (MinkUNet, SPVCNN, ...) is one :class:`ModelFamily` object registered in the
``lidarseg.models`` entry-point group. Each variant is a plain function ``f(num_classes, **options)``
returning a ready ``torch.nn.Module`` (timm style), so a variant's definition reads as code.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from lidarseg_cli.errors import ConfigError

if TYPE_CHECKING:
    from torch import nn

MODEL_API_VERSION = 1
"""Version of this interface; a model plugin declares the version it implements."""


@dataclass
class ModelFamily:
    """A named family of model variants and how to build each of them."""

    name: str
    representation: str
    variants: dict[str, Callable[..., nn.Module]]
    api_version: int = MODEL_API_VERSION
    description: str = ""
    default_variant: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def variant_names(self) -> list[str]:
        """The variant names in registration order."""
        return list(self.variants)

    def create(self, variant: str, *, num_classes: int, **options: Any) -> nn.Module:
        """Build ``variant`` for ``num_classes`` classes; raises :class:`ConfigError` if unknown."""
        builder = self.variants.get(variant)
        if builder is None:
            valid = ", ".join(self.variants)
            raise ConfigError(
                f"unknown {self.name} variant {variant!r}",
                hint=f"choose one of: {valid}",
            )
        return builder(num_classes=num_classes, **options)
