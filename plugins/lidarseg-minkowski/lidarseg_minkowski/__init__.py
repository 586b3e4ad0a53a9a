"""MinkowskiEngine 0.5.4 backend plugin for lidarseg (entry point ``minkowski`` in ``lidarseg.backends``)."""

from lidarseg_minkowski.backend import MinkowskiBackend, backend, from_me_weight, me_offset_permutation, to_me_weight

__all__ = ["MinkowskiBackend", "backend", "from_me_weight", "me_offset_permutation", "to_me_weight"]
