"""Dense ``torch.nn.functional`` references for the sparse convolutions, and the weight mapping.

Canonical sparse weight ``W[K, C_in, C_out]`` with ``K`` in C order over ``(d0, d1, d2)``:

* ``conv3d`` dense weight ``[C_out, C_in, k0, k1, k2]``: ``dense[o, i, d0, d1, d2] = W[kidx(d), i, o]``
  → ``W.permute(2, 1, 0).reshape(C_out, C_in, *kernel)``.
* ``conv_transpose3d`` dense weight ``[C_in, C_out, k0, k1, k2]``: ``dense[i, o, d] = W[kidx(d), i, o]``
  → ``W.permute(1, 2, 0).reshape(C_in, C_out, *kernel)``.

Dense grids are shifted so that every unbounded sparse output lands inside them.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

Triple = tuple[int, int, int]


def conv_weight_to_dense(weight: torch.Tensor, kernel: Triple) -> torch.Tensor:
    """Canonical ``[K, C_in, C_out]`` → ``F.conv3d`` weight ``[C_out, C_in, k0, k1, k2]``."""
    return weight.permute(2, 1, 0).reshape(weight.shape[2], weight.shape[1], *kernel)


def transposed_weight_to_dense(weight: torch.Tensor, kernel: Triple) -> torch.Tensor:
    """Canonical ``[K, C_in, C_out]`` → ``F.conv_transpose3d`` weight ``[C_in, C_out, k0, k1, k2]``."""
    return weight.permute(1, 2, 0).reshape(weight.shape[1], weight.shape[2], *kernel)


def scatter_dense(coords: torch.Tensor, feats: torch.Tensor, shift: Triple, size: Triple, batches: int) -> torch.Tensor:
    """Sparse sites → dense ``[B, C, D0, D1, D2]`` with coordinates shifted by ``shift``."""
    dense = feats.new_zeros(batches, feats.shape[1], *size)
    c = coords.long()
    dense[c[:, 0], :, c[:, 1] + shift[0], c[:, 2] + shift[1], c[:, 3] + shift[2]] = feats
    return dense


def gather_dense(dense: torch.Tensor, coords: torch.Tensor, shift: Triple) -> torch.Tensor:
    c = coords.long()
    return dense[c[:, 0], :, c[:, 1] + shift[0], c[:, 2] + shift[1], c[:, 3] + shift[2]]


def dense_subm(coords: torch.Tensor, feats: torch.Tensor, weight: torch.Tensor, kernel: Triple) -> torch.Tensor:
    """Submanifold conv evaluated densely (``padding = k // 2``) and read at the active sites."""
    shift = tuple(k // 2 for k in kernel)
    size = tuple(int(coords[:, a + 1].max()) + kernel[a] for a in range(3))
    batches = int(coords[:, 0].max()) + 1
    dense = scatter_dense(coords, feats, shift, size, batches)  # type: ignore[arg-type]
    out = F.conv3d(dense, conv_weight_to_dense(weight, kernel), padding=shift)
    return gather_dense(out, coords, shift)  # type: ignore[arg-type]


def _margins(kernel: Triple, stride: Triple) -> Triple:
    return tuple(math.ceil(k / s) for k, s in zip(kernel, stride, strict=True))  # type: ignore[return-value]


def dense_strided(
    coords: torch.Tensor,
    feats: torch.Tensor,
    weight: torch.Tensor,
    kernel: Triple,
    stride: Triple,
    padding: Triple,
    out_coords: torch.Tensor,
) -> torch.Tensor:
    """``c = o*s - p + d``: shift inputs by ``p + m*s`` so outputs land at ``o + m`` (padding 0)."""
    m = _margins(kernel, stride)
    shift = tuple(p + mm * s for p, mm, s in zip(padding, m, stride, strict=True))
    size = tuple(int(coords[:, a + 1].max()) + shift[a] + kernel[a] + 1 for a in range(3))
    batches = int(coords[:, 0].max()) + 1
    dense = scatter_dense(coords, feats, shift, size, batches)  # type: ignore[arg-type]
    out = F.conv3d(dense, conv_weight_to_dense(weight, kernel), stride=stride)
    return gather_dense(out, out_coords, m)


def dense_transposed(
    coarse: torch.Tensor,
    feats: torch.Tensor,
    weight: torch.Tensor,
    kernel: Triple,
    stride: Triple,
    padding: Triple,
    fine: torch.Tensor,
) -> torch.Tensor:
    """Adjoint of :func:`dense_strided`: coarse ``o + m`` → fine ``c + p + m*s`` (padding 0)."""
    m = _margins(kernel, stride)
    size = tuple(int(coarse[:, a + 1].max()) + m[a] + 2 for a in range(3))
    batches = int(coarse[:, 0].max()) + 1
    dense = scatter_dense(coarse, feats, m, size, batches)  # type: ignore[arg-type]
    out = F.conv_transpose3d(dense, transposed_weight_to_dense(weight, kernel), stride=stride)
    shift = tuple(p + mm * s for p, mm, s in zip(padding, m, stride, strict=True))
    return gather_dense(out, fine, shift)  # type: ignore[arg-type]
