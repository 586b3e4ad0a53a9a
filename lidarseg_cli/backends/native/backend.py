"""The native backend: pure PyTorch, any device torch runs on, the reference for every plugin."""

from __future__ import annotations

import math
from collections import Counter

import torch

from lidarseg_cli.backends.base import BACKEND_API_VERSION, OPS, Capabilities, SparseCache, SparseTensor, Triple
from lidarseg_cli.backends.native.conv import WORKSPACE, SparseConvFunction
from lidarseg_cli.backends.native.kernel_map import KernelMap, build_strided, build_submanifold
from lidarseg_cli.backends.points import PointOpsMixin, check_coords
from lidarseg_cli.errors import BackendError

DTYPES = ("float32", "float64", "bfloat16", "float16")


def _triple(value: int | tuple[int, ...] | list[int]) -> Triple:
    if isinstance(value, int):
        return (value, value, value)
    a, b, c = (int(v) for v in value)
    return (a, b, c)


class NativeBackend(PointOpsMixin):
    """Gather-GEMM-scatter sparse convolution with kernel maps built from sorted int64 keys.

    ``deterministic=True`` (or ``torch.use_deterministic_algorithms(True)``) scatters segment by
    segment so that results are bitwise reproducible on every device. ``stats`` counts kernel-map
    builds and cache hits (used by the tests and the benchmark).
    """

    name = "native"
    api_version = BACKEND_API_VERSION

    def __init__(self, deterministic: bool = False) -> None:
        self.deterministic = deterministic
        self.stats: Counter[str] = Counter()
        self.workspace = WORKSPACE

    def capabilities(self) -> Capabilities:
        devices = ("cpu", "cuda") if torch.cuda.is_available() else ("cpu",)
        return Capabilities(devices=devices, dtypes=DTYPES, ops=OPS)

    # -- tensors -------------------------------------------------------------------------------
    def sparse_tensor(self, coords: torch.Tensor, feats: torch.Tensor, stride: Triple = (1, 1, 1)) -> SparseTensor:
        if coords.ndim != 2 or coords.shape[1] != 4 or coords.is_floating_point():
            raise BackendError(
                f"sparse coordinates must be an integer tensor [N, 4] (batch, i, j, k), got "
                f"{coords.dtype} {tuple(coords.shape)}",
                hint="voxelize the points first (backend.voxelize)",
            )
        if feats.ndim != 2 or feats.shape[0] != coords.shape[0]:
            raise BackendError(
                f"sparse features must be [N, C] with N = {coords.shape[0]} sites, got {tuple(feats.shape)}"
            )
        self._check_device_dtype(feats, "sparse_tensor")
        coords = coords.to(device=feats.device, dtype=torch.int32).contiguous()
        check_coords(coords)
        stride = _triple(stride)
        cache = SparseCache()
        cache.coords[stride] = coords
        return SparseTensor(coords, feats, stride, self, cache)

    def _check_device_dtype(self, feats: torch.Tensor, where: str) -> None:
        caps = self.capabilities()
        if feats.device.type not in caps.devices:
            raise BackendError(
                f"the native backend cannot run on device '{feats.device}' ({where})",
                hint=f"supported here: {', '.join(caps.devices)}; move the model and batch with --device",
            )
        dtype = str(feats.dtype).removeprefix("torch.")
        if dtype not in caps.dtypes:
            raise BackendError(
                f"the native backend does not support dtype {dtype} ({where})",
                hint=f"use one of {', '.join(caps.dtypes)}",
            )

    # -- convolution ---------------------------------------------------------------------------
    def conv3d(
        self,
        x: SparseTensor,
        weight: torch.Tensor,
        bias: torch.Tensor | None,
        *,
        kernel_size: Triple,
        stride: Triple,
        padding: Triple,
        transposed: bool,
    ) -> SparseTensor:
        kernel, stride, padding = _triple(kernel_size), _triple(stride), _triple(padding)
        feats = x.feats
        self._check_device_dtype(feats, "conv3d")
        volume = math.prod(kernel)
        if weight.ndim != 3 or weight.shape[0] != volume or weight.shape[1] != feats.shape[1]:
            raise BackendError(
                f"conv3d weight {tuple(weight.shape)} does not match kernel {kernel} and "
                f"{feats.shape[1]} input channels",
                hint="weights use the canonical layout [K, C_in, C_out] (lidarseg.kio/1)",
            )
        km, out_coords, out_stride = self.kernel_map(x, kernel, stride, padding, transposed)
        device_type = feats.device.type
        if torch.is_autocast_enabled(device_type):
            dtype = torch.get_autocast_dtype(device_type)
            feats, weight = feats.to(dtype), weight.to(dtype)
        elif weight.dtype != feats.dtype:
            raise BackendError(
                f"conv3d weight dtype {weight.dtype} differs from feature dtype {feats.dtype}",
                hint="convert the model with .to(dtype) or run under torch.autocast",
            )
        if weight.device != feats.device:
            raise BackendError(
                f"conv3d weight on {weight.device} but features on {feats.device}",
                hint="move the model and the batch to the same device",
            )
        deterministic = self.deterministic or torch.are_deterministic_algorithms_enabled()
        with torch.autocast(device_type, enabled=False):
            out = SparseConvFunction.apply(feats, weight, km, deterministic)
        if bias is not None:
            out = out + bias.to(out.dtype)
        return SparseTensor(out_coords, out, out_stride, self, x.cache)

    def kernel_map(
        self, x: SparseTensor, kernel: Triple, stride: Triple, padding: Triple, transposed: bool
    ) -> tuple[KernelMap, torch.Tensor, Triple]:
        """The (cached) kernel map of a convolution on ``x``, its output coordinates and stride."""
        cache = x.cache.kernel_maps
        if stride == (1, 1, 1):
            if transposed or any(k % 2 == 0 for k in kernel):
                raise BackendError(
                    f"stride-1 convolution needs an odd kernel and no transpose, got kernel {kernel}"
                    f"{' transposed' if transposed else ''}",
                    hint="use an odd kernel for submanifold convolutions",
                )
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
            return km, x.coords, x.stride
        if any(s < 1 for s in stride) or any(k < 1 for k in kernel) or any(p < 0 for p in padding):
            raise BackendError(f"invalid convolution kernel {kernel}, stride {stride}, padding {padding}")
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
            out_stride = tuple(a * b for a, b in zip(x.stride, stride, strict=True))
            x.cache.coords.setdefault(out_stride, km.out_coords)  # type: ignore[arg-type]
            return km, km.out_coords, out_stride  # type: ignore[return-value]
        if any(a % b for a, b in zip(x.stride, stride, strict=True)):
            raise BackendError(f"transposed conv with stride {stride} cannot undo tensor stride {x.stride}")
        fine_stride: Triple = tuple(a // b for a, b in zip(x.stride, stride, strict=True))  # type: ignore[assignment]
        km = cache.get(("up", id(x.coords), kernel, stride, padding))
        if km is None or km.out_coords is not x.coords:
            fine = x.cache.coords.get(fine_stride)
            if fine is None:
                raise BackendError(
                    f"transposed conv to stride {fine_stride} has no finer coordinates in the cache",
                    hint="a transposed conv must follow the strided conv (same kernel/stride/padding) of that level",
                )
            km = build_strided(fine, kernel, stride, padding)
            self.stats["maps_built"] += 1
            if km.out_coords.shape != x.coords.shape or not torch.equal(km.out_coords, x.coords):
                raise BackendError(
                    f"transposed conv (kernel {kernel}, stride {stride}, padding {padding}) does not match "
                    f"the strided conv that produced this level",
                    hint="use the same kernel, stride and padding as the encoder's downsampling conv",
                )
            km = KernelMap(km.in_idx, km.out_idx, km.segments, None, km.n_in, km.n_out, fine, x.coords)
            cache[("up", id(x.coords), kernel, stride, padding)] = km
        else:
            self.stats["maps_reused"] += 1
        up = km.transposed()
        return up, up.out_coords, fine_stride


backend = NativeBackend()
"""The module-level instance registered as the ``native`` entry point."""
