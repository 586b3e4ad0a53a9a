"""Weight layout conversion between lidarseg's canonical layout and spconv 2.x.

Canonical (``lidarseg.kio/1``): ``W[K, C_in, C_out]``, ``K`` in C order over ``(d0, d1, d2)``.
spconv 2.x (``ALL_WEIGHT_IS_KRSC``): ``F[C_out, k0, k1, k2, C_in]`` with the kernel positions in the
same C order over the same spatial axes, so ``F[o, d0, d1, d2, i] = W[kidx(d), i, o]``.

The trap: spconv's *modules* compute a 1×1×1 convolution as ``features @ weight.view(C_in, C_out)``,
reinterpreting the raw memory of the ``[C_out, 1, 1, 1, C_in]`` parameter instead of transposing it.
A module weight for a 1×1×1 kernel must therefore hold ``W[0]`` (``[C_in, C_out]``) in raw memory;
:func:`to_spconv_module_weight` does that. The low-level ``indice_conv`` used by the adapter
transposes correctly, so it takes :func:`to_spconv_weight` for every kernel.
"""

from __future__ import annotations

import math

import torch

Triple = tuple[int, int, int]


def to_spconv_weight(weight: torch.Tensor, kernel: Triple) -> torch.Tensor:
    """Canonical ``[K, C_in, C_out]`` → spconv ``[C_out, k0, k1, k2, C_in]`` (contiguous)."""
    k, cin, cout = weight.shape
    if k != math.prod(kernel):
        raise ValueError(f"weight has {k} kernel positions, kernel {kernel} needs {math.prod(kernel)}")
    return weight.permute(2, 0, 1).reshape(cout, *kernel, cin).contiguous()


def from_spconv_weight(weight: torch.Tensor) -> torch.Tensor:
    """spconv ``[C_out, k0, k1, k2, C_in]`` → canonical ``[K, C_in, C_out]`` (contiguous)."""
    cout, cin = weight.shape[0], weight.shape[-1]
    return weight.reshape(cout, -1, cin).permute(1, 2, 0).contiguous()


def to_spconv_module_weight(weight: torch.Tensor, kernel: Triple) -> torch.Tensor:
    """The ``.weight`` a spconv ``SubMConv3d``/``SparseConv3d`` module needs to compute ``weight``.

    Equal to :func:`to_spconv_weight` except for a 1×1×1 kernel, where spconv views the parameter's
    raw memory as ``(C_in, C_out)``: the result is ``W[0]`` reshaped (not transposed) to
    ``[C_out, 1, 1, 1, C_in]``.
    """
    if math.prod(kernel) == 1:
        _, cin, cout = weight.shape
        return weight[0].contiguous().reshape(cout, 1, 1, 1, cin)
    return to_spconv_weight(weight, kernel)


def from_spconv_module_weight(weight: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`to_spconv_module_weight` (imports a spconv module checkpoint)."""
    cout, cin = weight.shape[0], weight.shape[-1]
    if math.prod(weight.shape[1:-1]) == 1:
        return weight.contiguous().reshape(1, cin, cout)
    return from_spconv_weight(weight)
