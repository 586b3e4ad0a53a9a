"""The native backend: pure PyTorch, any device torch runs on, the reference for every plugin."""

from __future__ import annotations

from collections import Counter

import torch

from lidarseg_cli.backends.base import OPS, BackendBase, Capabilities, ConvSpec, SparseTensor, Triple
from lidarseg_cli.backends.native.conv import WORKSPACE, SparseConvFunction
from lidarseg_cli.backends.native.kernel_map import KernelMap, build_strided, build_submanifold
from lidarseg_cli.backends.points import PointOpsMixin

DTYPES = ("float32", "float64", "bfloat16", "float16")


class NativeBackend(BackendBase, PointOpsMixin):
    """Gather-GEMM-scatter sparse convolution with kernel maps built from sorted int64 keys.

    ``deterministic=True`` (or ``torch.use_deterministic_algorithms(True)``) scatters segment by
    segment so that results are bitwise reproducible on every device. ``stats`` counts kernel-map
    builds and cache hits (used by the tests and the benchmark).
    """

    name = "native"

    def __init__(self, deterministic: bool = False) -> None:
        self.deterministic = deterministic
        self.stats: Counter[str] = Counter()
        self.workspace = WORKSPACE

    def capabilities(self) -> Capabilities:
        devices = ("cpu", "cuda") if torch.cuda.is_available() else ("cpu",)
        return Capabilities(devices=devices, dtypes=DTYPES, ops=OPS, kernel_maps=True)

    def release_memory(self) -> None:
        """Drop the gather/matmul workspaces kept between convolutions."""
        self.workspace.clear()

    # -- convolution ---------------------------------------------------------------------------
    def _conv(
        self, x: SparseTensor, feats: torch.Tensor, weight: torch.Tensor, spec: ConvSpec
    ) -> tuple[torch.Tensor, torch.Tensor, Triple]:
        km, out_coords, out_stride = self.kernel_map(x, *spec)
        deterministic = self.deterministic or torch.are_deterministic_algorithms_enabled()
        return SparseConvFunction.apply(feats, weight, km, deterministic), out_coords, out_stride

    def kernel_map(
        self, x: SparseTensor, kernel: Triple, stride: Triple, padding: Triple, transposed: bool
    ) -> tuple[KernelMap, torch.Tensor, Triple]:
        """The (cached) kernel map of a convolution on ``x``, its output coordinates and stride."""
        out_stride = self.output_stride(x, kernel, stride, padding, transposed)
        cache = x.cache.kernel_maps
        if stride == (1, 1, 1):
            key = ("subm", id(x.coords), kernel)
            km = cache.get(key)
            if km is None or km.in_coords is not x.coords:
                known = cache.get(("keys", id(x.coords)))
                if known is not None and known[0] is x.coords:
                    km = build_submanifold(x.coords, kernel, keys=known[1], assume_sorted=True)
                else:
                    km = build_submanifold(x.coords, kernel)
                cache[key] = km
                self.stats["maps_built"] += 1
            else:
                self.stats["maps_reused"] += 1
            return km, x.coords, out_stride
        if not transposed:
            key = ("down", id(x.coords), kernel, stride, padding)
            km = cache.get(key)
            if km is None or km.in_coords is not x.coords:
                km = build_strided(x.coords, kernel, stride, padding)
                cache[key] = km
                cache[("up", id(km.out_coords), kernel, stride, padding)] = km
                cache.setdefault(("keys", id(km.out_coords)), (km.out_coords, km.out_keys))
                self.stats["maps_built"] += 1
            else:
                self.stats["maps_reused"] += 1
            x.cache.coords.setdefault(out_stride, km.out_coords)
            return km, km.out_coords, out_stride
        up = cache.get(("up-adjoint", id(x.coords), kernel, stride, padding))
        if up is not None and up.in_coords is x.coords:  # kept: its layouts and CSR indices with it
            self.stats["maps_reused"] += 1
            return up, up.out_coords, out_stride
        km = cache.get(("up", id(x.coords), kernel, stride, padding))
        if km is None or km.out_coords is not x.coords:
            fine = self.finer_coords(x, out_stride)
            km = build_strided(fine, kernel, stride, padding)
            self.stats["maps_built"] += 1
            self.check_inverts(km.out_coords, x, kernel, stride, padding)
            km = KernelMap(km.in_idx, km.out_idx, km.segments, None, km.n_in, km.n_out, fine, x.coords)
            cache[("up", id(x.coords), kernel, stride, padding)] = km
        else:
            self.stats["maps_reused"] += 1
        up = km.transposed()
        cache[("up-adjoint", id(x.coords), kernel, stride, padding)] = up
        return up, up.out_coords, out_stride


backend = NativeBackend()
"""The module-level instance registered as the ``native`` entry point."""
