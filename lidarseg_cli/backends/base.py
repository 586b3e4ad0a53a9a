"""The sparse-backend interface: the sparse tensor type, capabilities and the backend protocol.

Every sparse-convolution backend (the built-in ``native`` one and the adapters shipped as plugins)
implements :class:`SparseBackend`. Models never talk to a library directly: they are built from the
backend-agnostic layers of :mod:`lidarseg_cli.backends.nn`, which hold their weights in the
canonical layout (:data:`WEIGHT_LAYOUT`) and call the backend that produced their input tensor.

Coordinate convention
    ``coords`` is an ``int32`` tensor ``[N, 4]`` of ``(batch, i, j, k)`` in the *level's own*
    integer units: a tensor of cumulative stride ``(2, 2, 2)`` has coordinates ``floor(c / 2)`` of
    the stride-1 level. ``stride`` records the cumulative tensor stride per spatial dimension.

Convolution semantics (all backends must agree with the native backend, the reference)
    * ``stride == (1, 1, 1)``: submanifold convolution, output coordinates = input coordinates, odd
      kernel centred on the site (offsets ``-(k // 2) .. k // 2``).
    * strided (``transposed=False``): output site ``o`` receives input ``c`` through kernel offset
      ``d`` (``0 <= d < k`` per dimension) where ``c = o * s - p + d``; the output coordinates are
      every ``o`` reached by at least one active input (no grid bound).
    * transposed (``transposed=True``): the adjoint of the strided convolution with the same kernel,
      stride and padding that produced this level; the output coordinates are those of the finer
      level, taken from the shared cache.

Canonical weight layout (``WEIGHT_LAYOUT``)
    ``weight`` has shape ``[K, C_in, C_out]`` with ``K = k0 * k1 * k2`` kernel offsets enumerated in
    C order over ``(d0, d1, d2)`` (the last dimension fastest), ``d`` as above for strided and
    transposed convolutions and ``d + k // 2`` for submanifold ones.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

if TYPE_CHECKING:
    import torch

WEIGHT_LAYOUT = "lidarseg.kio/1"
"""Name of the canonical layout of convolution weights, recorded in checkpoints."""

BACKEND_API_VERSION = 1
"""Version of this interface; a backend plugin declares the version it implements."""

Triple = tuple[int, int, int]

OPS = (
    "subm_conv",
    "strided_conv",
    "transposed_conv",
    "anisotropic",
    "voxelize",
    "devoxelize",
    "devoxelize_trilinear",
    "backward",
)
"""Operation names a backend can declare in :attr:`Capabilities.ops`."""


@dataclass(frozen=True)
class Capabilities:
    """What a backend can do here and now, so callers can refuse clearly instead of crashing."""

    devices: tuple[str, ...]
    dtypes: tuple[str, ...]
    ops: tuple[str, ...] = OPS
    available: bool = True
    reason: str = ""

    def supports(self, *, device: str | None = None, dtype: str | None = None, op: str | None = None) -> bool:
        """True when the device type, dtype name and operation are all supported."""
        if not self.available:
            return False
        if device is not None and device.split(":")[0] not in self.devices:
            return False
        if dtype is not None and dtype.removeprefix("torch.") not in self.dtypes:
            return False
        return op is None or op in self.ops


@dataclass
class SparseCache:
    """State shared by every tensor derived from one input: coordinates per stride and kernel maps.

    Backends store whatever they can reuse here (kernel maps keyed by their own keys); layers
    never touch it directly.
    """

    coords: dict[Triple, torch.Tensor] = field(default_factory=dict)
    kernel_maps: dict[Any, Any] = field(default_factory=dict)


@dataclass
class SparseTensor:
    """Integer coordinates with batch index, features, tensor stride and the shared cache."""

    coords: torch.Tensor
    feats: torch.Tensor
    stride: Triple
    backend: SparseBackend
    cache: SparseCache

    def replace(self, feats: torch.Tensor) -> SparseTensor:
        """The same sites with new features (for batch norm, activations, heads)."""
        return SparseTensor(self.coords, feats, self.stride, self.backend, self.cache)

    @property
    def num_sites(self) -> int:
        return int(self.coords.shape[0])


@runtime_checkable
class SparseBackend(Protocol):
    """A sparse-convolution library behind one interface.

    Registered in the ``lidarseg.backends`` entry-point group; the entry point points at an object
    (usually a module-level instance) implementing this protocol.
    """

    name: str
    api_version: int

    def capabilities(self) -> Capabilities:
        """Devices, dtypes and ops supported here, and whether the library is usable at all."""
        ...

    def sparse_tensor(self, coords: torch.Tensor, feats: torch.Tensor, stride: Triple = (1, 1, 1)) -> SparseTensor:
        """Wrap integer coordinates ``[N, 4]`` and features ``[N, C]`` into a fresh tensor."""
        ...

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
        """Sparse convolution with the canonical-layout weight ``[K, C_in, C_out]``."""
        ...
