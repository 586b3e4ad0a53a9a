"""``jitter``: Gaussian noise on the coordinates, clipped; labels and instance ids travel unchanged.

The augmentation contract (``docs/plugins.md``, *Augmentations*): ``points`` is ``[N, F]`` with
x, y, z, intensity first; only x, y, z change here and every other column is kept; the inputs are
not modified; all randomness comes from ``rng``. A mixing transform would also declare
``mixes = True`` and take a keyword ``other=(points, labels, instance)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Jitter:
    """Add N(0, sigma) to x, y, z, clipped to +-clip metres."""

    sigma: float = 0.01
    clip: float = 0.05
    api_version: int = 1

    def __call__(
        self,
        points: np.ndarray,
        labels: np.ndarray | None,
        instance: np.ndarray | None,
        rng: np.random.Generator,
    ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        noise = np.clip(rng.normal(0.0, self.sigma, size=(points.shape[0], 3)), -self.clip, self.clip)
        out = points.copy()
        out[:, :3] += noise.astype(points.dtype)
        return out, labels, instance
