"""spconv 2.x backend plugin for lidarseg (entry point ``spconv`` in ``lidarseg.backends``)."""

from lidarseg_spconv.backend import SpconvBackend, SpconvConvFunction, backend
from lidarseg_spconv.weights import (
    from_spconv_module_weight,
    from_spconv_weight,
    to_spconv_module_weight,
    to_spconv_weight,
)

__all__ = [
    "SpconvBackend",
    "SpconvConvFunction",
    "backend",
    "from_spconv_module_weight",
    "from_spconv_weight",
    "to_spconv_module_weight",
    "to_spconv_weight",
]
