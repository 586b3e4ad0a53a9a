"""Spherical range-image projection (CENet) and frustum regions (FRNet), vectorised in torch.

A point at ``(x, y, z)`` with range ``r = ‖xyz‖`` falls into column ``u = ⌊½(1 − atan2(y, x)/π)·W⌋``
and row ``v = ⌊(1 − (asin(z/r) + |fov_down|)/fov)·H⌋``, both clamped into the image, so every point
has a pixel (points above / below the vertical field of view land in the first / last row). In the
range image the *nearest* point wins a pixel (a scatter-min over ranges, ties → lowest point index);
the 5 channels ``[range, x, y, z, intensity]`` are normalised with the SemanticKITTI sensor means and
stds of CENet and are 0 at empty pixels. FRNet's frustum regions are the same pixels, without any
winner: a frustum holds every point whose pixel it is.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

__all__ = [
    "SENSOR_MEANS",
    "SENSOR_STDS",
    "RangeImage",
    "frustum_index",
    "pixel_coordinates",
    "pixel_labels",
    "range_projection",
]

SENSOR_MEANS: tuple[float, ...] = (11.71279, -0.1023471, 0.4952, -1.0545, 0.2877)
"""Means of [range, x, y, z, intensity] (CENet, SemanticKITTI)."""
SENSOR_STDS: tuple[float, ...] = (10.24, 12.295865, 9.4287, 0.8643, 0.1450)
"""Standard deviations of [range, x, y, z, intensity] (CENet, SemanticKITTI)."""


def _as_tensor(x: torch.Tensor | np.ndarray) -> torch.Tensor:
    return x if isinstance(x, torch.Tensor) else torch.from_numpy(np.ascontiguousarray(x))


@dataclass
class RangeImage:
    """One scan's range image and the point ↔ pixel maps.

    ``proj_index [H, W]`` int64: index of the point that owns the pixel, −1 where empty;
    ``px``, ``py [N]`` int64: column / row of every point; ``image [5, H, W]``: normalised
    ``[range, x, y, z, intensity]`` (0 where empty); ``mask [H, W]`` bool: filled pixels;
    ``proj_range [H, W]``: raw range of the owner (−1 where empty); ``depth [N]``: range of every point.
    """

    proj_index: torch.Tensor
    px: torch.Tensor
    py: torch.Tensor
    image: torch.Tensor
    mask: torch.Tensor
    proj_range: torch.Tensor
    depth: torch.Tensor

    @property
    def height(self) -> int:
        return int(self.proj_index.shape[0])

    @property
    def width(self) -> int:
        return int(self.proj_index.shape[1])

    @property
    def pixel(self) -> torch.Tensor:
        """Flat pixel index ``py·W + px`` of every point, ``[N]``."""
        return self.py * self.width + self.px

    def winners(self) -> torch.Tensor:
        """Boolean ``[N]``: the point owns its pixel (it is the nearest point there)."""
        n = self.px.shape[0]
        own = torch.zeros(n, dtype=torch.bool, device=self.px.device)
        idx = self.proj_index[self.mask]
        own[idx] = True
        return own


def pixel_coordinates(
    xyz: torch.Tensor | np.ndarray,
    height: int,
    width: int,
    fov_up_deg: float,
    fov_down_deg: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Row ``py``, column ``px`` (int64, clamped into the image) and range of every point of ``xyz [N, 3]``."""
    xyz = _as_tensor(xyz).float()
    if xyz.dim() != 2 or xyz.shape[1] < 3:
        raise ValueError(f"xyz must be [N, 3], got {tuple(xyz.shape)}")
    if fov_up_deg <= fov_down_deg:
        raise ValueError(f"fov_up ({fov_up_deg}) must be above fov_down ({fov_down_deg})")
    fov_up, fov_down = math.radians(fov_up_deg), math.radians(fov_down_deg)
    fov = fov_up - fov_down
    x, y, z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    depth = torch.linalg.vector_norm(xyz[:, :3], dim=1)
    yaw = -torch.atan2(y, x)
    pitch = torch.asin((z / depth.clamp_min(1e-6)).clamp(-1.0, 1.0))
    u = 0.5 * (yaw / math.pi + 1.0) * width
    v = (1.0 - (pitch - fov_down) / fov) * height
    px = torch.floor(u).clamp(0, width - 1).long()
    py = torch.floor(v).clamp(0, height - 1).long()
    return py, px, depth


def frustum_index(
    xyz: torch.Tensor | np.ndarray,
    height: int,
    width: int,
    fov_up_deg: float,
    fov_down_deg: float,
    stride: int = 1,
) -> torch.Tensor:
    """Flat frustum (pixel) index ``(py // s)·(W // s) + px // s`` of every point, ``[N]`` int64."""
    py, px, _ = pixel_coordinates(xyz, height, width, fov_up_deg, fov_down_deg)
    return (py // stride) * (width // stride) + px // stride


def range_projection(
    xyz: torch.Tensor | np.ndarray,
    intensity: torch.Tensor | np.ndarray,
    height: int = 64,
    width: int = 2048,
    fov_up_deg: float = 3.0,
    fov_down_deg: float = -25.0,
    means: Sequence[float] | None = SENSOR_MEANS,
    stds: Sequence[float] | None = SENSOR_STDS,
) -> RangeImage:
    """Project one scan into a ``[5, H, W]`` range image where the nearest point wins each pixel.

    ``means`` / ``stds`` of ``None`` leave the channels unnormalised.
    """
    xyz = _as_tensor(xyz).float()
    intensity = _as_tensor(intensity).float().reshape(-1)
    n = xyz.shape[0]
    if intensity.shape[0] != n:
        raise ValueError(f"intensity has {intensity.shape[0]} values for {n} points")
    device = xyz.device
    py, px, depth = pixel_coordinates(xyz, height, width, fov_up_deg, fov_down_deg)
    pixel = py * width + px
    hw = height * width

    # nearest point per pixel: scatter-min over ranges, then the lowest index among exact ties
    inf = torch.full((hw,), float("inf"), device=device)
    nearest = inf.scatter_reduce(0, pixel, depth, reduce="amin", include_self=True)
    candidate = depth == nearest[pixel]
    idx = torch.arange(n, device=device)
    big = torch.full((hw,), n, dtype=torch.int64, device=device)
    owner = big.scatter_reduce(0, pixel[candidate], idx[candidate], reduce="amin", include_self=True)
    mask_flat = owner < n
    proj_index = torch.where(mask_flat, owner, torch.full_like(owner, -1))

    values = torch.stack([depth, xyz[:, 0], xyz[:, 1], xyz[:, 2], intensity], dim=0)  # [5, N]
    image = torch.zeros((5, hw), device=device)
    filled = proj_index[mask_flat]
    channels = values[:, filled]
    if means is not None and stds is not None:
        m = torch.tensor(list(means), device=device).view(5, 1)
        s = torch.tensor(list(stds), device=device).view(5, 1)
        channels = (channels - m) / s
    image[:, mask_flat] = channels
    proj_range = torch.full((hw,), -1.0, device=device)
    proj_range[mask_flat] = depth[filled]
    return RangeImage(
        proj_index=proj_index.view(height, width),
        px=px,
        py=py,
        image=image.view(5, height, width),
        mask=mask_flat.view(height, width),
        proj_range=proj_range.view(height, width),
        depth=depth,
    )


def pixel_labels(
    pixel: torch.Tensor,
    labels: torch.Tensor,
    num_pixels: int,
    num_classes: int,
    ignore_index: int = 255,
) -> torch.Tensor:
    """Majority label of the points in each pixel / frustum, ``[num_pixels]``; ignore where none is labelled.

    Ignored labels do not vote; ties go to the lowest class id.
    """
    labels = labels.long()
    keep = (labels != ignore_index) & (labels >= 0) & (labels < num_classes)
    votes = torch.bincount(pixel[keep] * num_classes + labels[keep], minlength=num_pixels * num_classes)
    votes = votes[: num_pixels * num_classes].view(num_pixels, num_classes)
    best = votes.argmax(dim=1)
    return torch.where(votes.sum(dim=1) > 0, best, torch.full_like(best, ignore_index))
