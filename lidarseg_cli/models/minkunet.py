"""MinkUNet: a sparse 3D residual U-Net on voxels (the six variants of the report, timm style).

Shape (SPEC §2): voxelize → stem (two 3³ conv-BN-ReLU, 4 → base → base) → 4 encoder stages (k=2/s=2
conv-BN-ReLU keeping channels, then residual blocks) → 4 decoder stages (k=2/s=2 transposed
conv-BN-ReLU, concat the encoder skip of the same stride, residual blocks) → ``Linear`` head →
voxel logits back-projected to every original point.

Where parameters sit (this is what makes the counts exact): no convolution has a bias, every
convolution is followed by a ``BatchNorm`` with affine weight and bias, and the only bias-carrying
layer is the head ``Linear(C_last, num_classes)``. A block's shortcut is a 1×1 conv + BN exactly
when its input and output channels differ (the first block of every stage).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Annotated, Any, ClassVar

import torch
from pydantic import Field, model_validator
from torch import nn

from lidarseg_cli.backends import nn as snn
from lidarseg_cli.backends.base import SparseBackend, SparseTensor
from lidarseg_cli.backends.grid import GRID_ALIGN
from lidarseg_cli.backends.points import Voxelization, voxelize
from lidarseg_cli.data.batch import IGNORE_INDEX, PointBatch
from lidarseg_cli.errors import DataError
from lidarseg_cli.models.api import (
    Capabilities,
    Integer,
    ModelFamily,
    Number,
    OnnxSpec,
    Segmentor,
    TilingSpec,
    VoxelProfile,
    check_num_classes,
)
from lidarseg_cli.models.losses import cross_entropy, lovasz_softmax
from lidarseg_cli.models.sparse import SparseBackendMixin, SparseOptions

__all__ = [
    "BasicBlock",
    "Bottleneck",
    "MinkUNet",
    "MinkUNetBackbone",
    "MinkUNetConfig",
    "MinkUNetOptions",
    "family",
    "minkunet18_w16",
    "minkunet18_w20",
    "minkunet18_w32",
    "minkunet34_w32",
    "minkunet50_w32",
    "minkunet101_w32",
    "receptive_field",
]


# --------------------------------------------------------------------------------------------------
# Layers and blocks


class ConvBNReLU(nn.Module):
    """Sparse conv (no bias) → BN → ReLU; with ``k=2, s=2`` it is a down- or (transposed) upsampler."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int = 3,
        stride: int = 1,
        transposed: bool = False,
    ) -> None:
        super().__init__()
        self.conv = snn.Conv3d(in_channels, out_channels, kernel_size, stride, transposed=transposed)
        self.bn = snn.BatchNorm(out_channels)
        self.act = snn.ReLU(inplace=True)

    def forward(self, x: SparseTensor) -> SparseTensor:
        return self.act(self.bn(self.conv(x)))


class Projection(nn.Module):
    """The 1×1 conv + BN shortcut of a block whose channel count changes."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.conv = snn.Conv3d(in_channels, out_channels, kernel_size=1)
        self.bn = snn.BatchNorm(out_channels)

    def forward(self, x: SparseTensor) -> SparseTensor:
        return self.bn(self.conv(x))


def _shortcut(in_channels: int, out_channels: int) -> Projection | None:
    return Projection(in_channels, out_channels) if in_channels != out_channels else None


def _residual(out: SparseTensor, identity: SparseTensor) -> SparseTensor:
    return out.replace((out.feats + identity.feats).relu_())  # in place on the fresh sum: one buffer less


class BasicBlock(nn.Module):
    """3³ conv-BN-ReLU → 3³ conv-BN, plus the (projected) input, then ReLU; output ``planes``."""

    expansion: ClassVar[int] = 1

    def __init__(self, in_channels: int, planes: int) -> None:
        super().__init__()
        self.conv1 = snn.Conv3d(in_channels, planes, 3)
        self.bn1 = snn.BatchNorm(planes)
        self.act = snn.ReLU(inplace=True)
        self.conv2 = snn.Conv3d(planes, planes, 3)
        self.bn2 = snn.BatchNorm(planes)
        self.shortcut = _shortcut(in_channels, planes)

    def forward(self, x: SparseTensor) -> SparseTensor:
        out = self.act(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return _residual(out, x if self.shortcut is None else self.shortcut(x))


class Bottleneck(nn.Module):
    """1×1 conv-BN-ReLU → 3³ conv-BN-ReLU → 1×1 conv-BN (×4 channels), plus shortcut, then ReLU."""

    expansion: ClassVar[int] = 4

    def __init__(self, in_channels: int, planes: int) -> None:
        super().__init__()
        out_channels = planes * self.expansion
        self.conv1 = snn.Conv3d(in_channels, planes, 1)
        self.bn1 = snn.BatchNorm(planes)
        self.conv2 = snn.Conv3d(planes, planes, 3)
        self.bn2 = snn.BatchNorm(planes)
        self.conv3 = snn.Conv3d(planes, out_channels, 1)
        self.bn3 = snn.BatchNorm(out_channels)
        self.act = snn.ReLU(inplace=True)
        self.shortcut = _shortcut(in_channels, out_channels)

    def forward(self, x: SparseTensor) -> SparseTensor:
        out = self.act(self.bn1(self.conv1(x)))
        out = self.act(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return _residual(out, x if self.shortcut is None else self.shortcut(x))


Block = type[BasicBlock] | type[Bottleneck]
_BLOCKS: dict[str, Block] = {"basic": BasicBlock, "bottleneck": Bottleneck}


def _blocks(block: Block, in_channels: int, planes: int, n: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for _ in range(n):
        layers.append(block(in_channels, planes))
        in_channels = planes * block.expansion
    return nn.Sequential(*layers)


class EncoderStage(nn.Module):
    """Halve the resolution (k=2, s=2, channels kept), then residual blocks."""

    def __init__(self, block: Block, in_channels: int, planes: int, n: int) -> None:
        super().__init__()
        self.down = ConvBNReLU(in_channels, in_channels, kernel_size=2, stride=2)
        self.blocks = _blocks(block, in_channels, planes, n)

    def forward(self, x: SparseTensor) -> SparseTensor:
        return self.blocks(self.down(x))


class DecoderStage(nn.Module):
    """Double the resolution (transposed k=2, s=2), concat the encoder skip, then residual blocks."""

    def __init__(
        self,
        block: Block,
        in_channels: int,
        skip_channels: int,
        planes: int,
        n: int,
    ) -> None:
        super().__init__()
        self.up = ConvBNReLU(in_channels, planes, kernel_size=2, stride=2, transposed=True)
        self.blocks = _blocks(block, planes + skip_channels, planes, n)

    def forward(self, x: SparseTensor, skip: SparseTensor) -> SparseTensor:
        return self.blocks(snn.cat([self.up(x), skip]))


# --------------------------------------------------------------------------------------------------
# Backbone


@dataclass(frozen=True)
class MinkUNetConfig:
    """Architecture of one variant: block type, stem width, per-stage planes and block counts."""

    block: str
    base: int
    encoder_channels: tuple[int, int, int, int]
    decoder_channels: tuple[int, int, int, int]
    encoder_blocks: tuple[int, int, int, int]
    decoder_blocks: tuple[int, int, int, int] = (2, 2, 2, 2)
    in_channels: int = 4

    @property
    def out_channels(self) -> int:
        """Channels of the last decoder stage, the head's input."""
        return self.decoder_channels[-1] * _BLOCKS[self.block].expansion


class MinkUNetBackbone(nn.Module):
    """Stem, 4 encoder stages (strides 2..16) and 4 decoder stages back to stride 1."""

    def __init__(self, config: MinkUNetConfig) -> None:
        super().__init__()
        block = _BLOCKS[config.block]
        self.config = config
        self.stem = nn.Sequential(ConvBNReLU(config.in_channels, config.base), ConvBNReLU(config.base, config.base))
        skips = [config.base]
        channels = config.base
        encoder = []
        for planes, n in zip(config.encoder_channels, config.encoder_blocks, strict=True):
            encoder.append(EncoderStage(block, channels, planes, n))
            channels = planes * block.expansion
            skips.append(channels)
        self.encoder = nn.ModuleList(encoder)
        decoder = []
        for i, (planes, n) in enumerate(zip(config.decoder_channels, config.decoder_blocks, strict=True)):
            decoder.append(DecoderStage(block, channels, skips[-2 - i], planes, n))
            channels = planes * block.expansion
        self.decoder = nn.ModuleList(decoder)
        self.out_channels = channels

    def forward(self, x: SparseTensor) -> SparseTensor:
        x = self.stem(x)
        skips = [x]
        for stage in self.encoder:
            x = stage(x)
            skips.append(x)
        skips.pop()  # the stride-16 output is the decoder's input, not a skip
        for stage in self.decoder:
            x = stage(x, skips.pop())
        return x


def receptive_field(config: MinkUNetConfig) -> int:
    """Conservative receptive-field radius of the backbone in stride-1 voxels (what a tile's overlap needs).

    Every 3³ convolution at stride ``s`` reaches ``s`` voxels further, a k=2/s=2 down- or
    up-sampling ``2s`` (the parent cell spans ``2s`` voxels).
    """
    per_block = 2 if config.block == "basic" else 1  # 3³ convolutions per residual block
    radius = 2  # the stem's two 3³ convolutions
    stride = 1
    for n in config.encoder_blocks:
        stride *= 2
        radius += 2 * stride + per_block * n * stride
    for n in config.decoder_blocks:
        radius += 2 * stride
        stride //= 2
        radius += per_block * n * stride
    return radius


# --------------------------------------------------------------------------------------------------
# Segmentor


class MinkUNet(SparseBackendMixin, Segmentor, nn.Module):
    """Voxel segmentor: voxelize → MinkUNet backbone → ``Linear`` head → logits for every point.

    * :meth:`forward` returns logits ``[N, num_classes]`` for *every* point of the batch, in the
      batch's order (the voxel cap is never applied here), so evaluation covers all points.
    * :meth:`forward_train` applies the training voxel cap (``max_voxels`` per scan, only in
      training mode): it returns logits for the points of the kept voxels and their indices into
      the batch; supervise with ``model.loss(logits, batch.labels[point_index])``.

    The backend comes from the ``backend`` argument of the call, else the one given at
    construction, else the built-in native backend.

    ``input_scale`` multiplies the point features (x, y, z, intensity) channel by channel before
    the first convolution: raw coordinates span tens of metres and intensity [0, 1], so without it
    the intensity cue is learnt slowly. ``lovasz_weight`` adds Lovász-softmax to the loss.
    """

    def __init__(
        self,
        config: MinkUNetConfig,
        num_classes: int,
        *,
        voxel_size: float = 0.05,
        max_voxels: int | None = None,
        lovasz_weight: float = 0.0,
        input_scale: Sequence[float] | None = None,
        backend: SparseBackend | None = None,
        grid_align: int = GRID_ALIGN,
        variant: str = "",
    ) -> None:
        super().__init__()
        self.config = config
        self.num_classes = num_classes
        self.voxel_size = float(voxel_size)
        self.grid_align = int(grid_align)
        self.max_voxels = max_voxels
        self.lovasz_weight = float(lovasz_weight)
        scale = torch.tensor(list(input_scale) if input_scale is not None else [], dtype=torch.float32)
        self.register_buffer("input_scale", scale, persistent=False)  # rebuilt from the config, not saved
        self.variant = variant
        self.backend = backend
        self.backbone = MinkUNetBackbone(config)
        self.head = nn.Linear(self.backbone.out_channels, num_classes)

    def voxelize(self, batch: PointBatch) -> Voxelization:
        """The batch's voxel grid at ``voxel_size`` (floor, from each scan's ``grid_align``-aligned minimum; sorted)."""
        if batch.points.shape[1] < self.config.in_channels:
            raise DataError(
                f"MinkUNet needs {self.config.in_channels} point features, the batch has {batch.points.shape[1]}"
            )
        return voxelize(batch.points[:, :3], self.voxel_size, batch.batch_index, self.grid_align)

    def forward_voxels(
        self, points: torch.Tensor, voxels: Voxelization, backend: SparseBackend | None = None
    ) -> torch.Tensor:
        """Logits ``[V, num_classes]`` of the voxels, each fed the features of its first point."""
        backend = self.resolve_backend(backend)
        feats = points[voxels.first, : self.config.in_channels]
        if self.input_scale.numel():
            feats = feats * self.input_scale.to(feats.dtype)
        feats = feats.to(self.head.weight.dtype)  # the model's dtype
        x = backend.sparse_tensor(voxels.coords, feats)
        return self.head(self.backbone(x).feats)

    def forward(self, batch: PointBatch, backend: SparseBackend | None = None) -> torch.Tensor:
        """Logits ``[N, num_classes]`` for every point of ``batch``, in the batch's point order."""
        voxels = self.voxelize(batch)
        return self.forward_voxels(batch.points, voxels, backend)[voxels.inverse]

    def forward_train(
        self, batch: PointBatch, backend: SparseBackend | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(logits [M, C], point_index [M])`` after the training voxel cap (all points without one)."""
        voxels, point_index = self.training_cap(self.voxelize(batch))
        return self.forward_voxels(batch.points, voxels, backend)[voxels.inverse], point_index

    def loss(self, logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
        """Cross-entropy over points whose label is not ``IGNORE_INDEX`` (0 if there are none).

        The report's recipe is cross-entropy alone; ``lovasz_weight > 0`` adds that multiple of the
        Lovász-softmax loss, which optimises IoU directly and helps rare classes in short schedules.
        """
        labels = labels.long()
        loss = cross_entropy(logits, labels, ignore_index=IGNORE_INDEX)
        if self.lovasz_weight:
            probs = torch.softmax(logits.float(), dim=1)
            loss = loss + self.lovasz_weight * lovasz_softmax(probs, labels, ignore_index=IGNORE_INDEX)
        return loss

    def training_loss(self, batch: PointBatch, backend: SparseBackend | None = None) -> torch.Tensor:
        """One supervised step's loss: :meth:`forward_train` then :meth:`loss` on the kept points."""
        if batch.labels is None:
            raise DataError("a training batch needs labels")
        logits, point_index = self.forward_train(batch, backend)
        return self.loss(logits, batch.labels[point_index])

    def capabilities(self) -> Capabilities:
        """Tiled inference (voxel logits per window), the voxel profiling hooks and ONNX export."""
        return Capabilities(
            tiling=TilingSpec(
                voxel_size=self.voxel_size,
                receptive_field=receptive_field(self.config),
                voxelize=self.voxelize,
                window_logits=lambda points, window: self.forward_voxels(points, window),
                per_voxel=True,
            ),
            voxel_profile=VoxelProfile(
                voxelize=self.voxelize, voxel_logits=lambda points, voxels: self.forward_voxels(points, voxels)
            ),
            onnx=self._onnx_spec(),
        )

    # ONNX export (lidarseg_cli.export): the whole network on voxels, kernel maps as graph inputs
    def _onnx_spec(self) -> OnnxSpec:
        from lidarseg_cli.export.graphs import sparse_onnx_spec, traced_voxels

        def run(backend: SparseBackend, t: dict[str, torch.Tensor]) -> torch.Tensor:
            return self.forward_voxels(t["points"], traced_voxels(t, self.voxel_size), backend)[t["inverse"]]

        return sparse_onnx_spec(
            self, run, lambda: {"kind": "voxel", "voxel_size": [self.voxel_size] * 3, "grid_align": self.grid_align}
        )

    def extra_repr(self) -> str:
        return f"variant={self.variant!r}, num_classes={self.num_classes}, voxel_size={self.voxel_size}"


# --------------------------------------------------------------------------------------------------
# Variants

_W32 = {
    "base": 32,
    "encoder_channels": (32, 64, 128, 256),
    "decoder_channels": (256, 128, 96, 96),
}


def _width(scale: float) -> dict[str, Any]:
    """W32 channels times ``scale``, truncated (W16 = 0.5, W20 = 0.64)."""

    def scaled(channels: Sequence[int]) -> tuple[int, int, int, int]:
        a, b, c, d = (int(ch * scale) for ch in channels)
        return (a, b, c, d)

    return {
        "base": int(_W32["base"] * scale),
        "encoder_channels": scaled(_W32["encoder_channels"]),
        "decoder_channels": scaled(_W32["decoder_channels"]),
    }


CONFIGS: dict[str, MinkUNetConfig] = {
    "18-w16": MinkUNetConfig(block="basic", encoder_blocks=(2, 2, 2, 2), **_width(0.5)),
    "18-w20": MinkUNetConfig(block="basic", encoder_blocks=(2, 2, 2, 2), **_width(0.64)),
    "18-w32": MinkUNetConfig(block="basic", encoder_blocks=(2, 2, 2, 2), **_W32),
    "34-w32": MinkUNetConfig(block="basic", encoder_blocks=(2, 3, 4, 6), **_W32),
    "50-w32": MinkUNetConfig(block="bottleneck", encoder_blocks=(2, 3, 4, 6), **_W32),
    "101-w32": MinkUNetConfig(block="bottleneck", encoder_blocks=(2, 3, 4, 23), **_W32),
}
"""Architecture of every variant, by variant name."""

PositiveNumber = Annotated[Number, Field(gt=0)]


class MinkUNetOptions(SparseOptions):
    """MinkUNet's ``model.options``."""

    label: ClassVar[str] = "MinkUNet"

    lovasz_weight: Annotated[Number, Field(ge=0)] = 0.0
    """Weight of the Lovász-softmax term added to cross-entropy (0: cross-entropy alone)."""
    input_scale: list[PositiveNumber] | None = None
    """Per-channel multipliers of the point features before the first convolution."""
    in_channels: Annotated[Integer, Field(ge=1)] = 4
    """Point features fed to the stem (x, y, z, intensity, ...)."""

    @model_validator(mode="after")
    def _one_scale_per_feature(self) -> MinkUNetOptions:
        if self.input_scale is not None and len(self.input_scale) != self.in_channels:
            raise ValueError(f"input_scale needs {self.in_channels} positive numbers (one per point feature)")
        return self


def _build(variant: str, num_classes: int, options: dict[str, Any]) -> MinkUNet:
    opts = MinkUNetOptions.parse(options)
    config = replace(CONFIGS[variant], in_channels=opts.in_channels)  # a config field, not an argument
    return MinkUNet(config, check_num_classes(num_classes), variant=variant, **opts.kwargs(exclude={"in_channels"}))


def minkunet18_w16(num_classes: int = 19, **options: Any) -> MinkUNet:
    """MinkUNet-18-W16: basic blocks, base 16 (5,435,235 parameters with 19 classes)."""
    return _build("18-w16", num_classes, options)


def minkunet18_w20(num_classes: int = 19, **options: Any) -> MinkUNet:
    """MinkUNet-18-W20: basic blocks, 0.64 × W32 channels (8,771,298 parameters with 19 classes)."""
    return _build("18-w20", num_classes, options)


def minkunet18_w32(num_classes: int = 19, **options: Any) -> MinkUNet:
    """MinkUNet-18-W32: basic blocks, base 32 (21,723,315 parameters with 19 classes)."""
    return _build("18-w32", num_classes, options)


def minkunet34_w32(num_classes: int = 19, **options: Any) -> MinkUNet:
    """MinkUNet-34-W32: basic blocks 2,3,4,6 (37,875,123 parameters with 19 classes)."""
    return _build("34-w32", num_classes, options)


def minkunet50_w32(num_classes: int = 19, **options: Any) -> MinkUNet:
    """MinkUNet-50-W32: expansion-4 bottlenecks 2,3,4,6 (about 31.78 M parameters)."""
    return _build("50-w32", num_classes, options)


def minkunet101_w32(num_classes: int = 19, **options: Any) -> MinkUNet:
    """MinkUNet-101-W32: expansion-4 bottlenecks 2,3,4,23 (about 70.83 M parameters)."""
    return _build("101-w32", num_classes, options)


family = ModelFamily(
    name="minkunet",
    representation="voxel",
    variants={
        "18-w16": minkunet18_w16,
        "18-w20": minkunet18_w20,
        "18-w32": minkunet18_w32,
        "34-w32": minkunet34_w32,
        "50-w32": minkunet50_w32,
        "101-w32": minkunet101_w32,
    },
    description="Sparse 3D residual U-Net on voxels (MinkowskiNet); options: "
    + ", ".join(MinkUNetOptions.option_names()),
    default_variant="34-w32",
    options=MinkUNetOptions,
)
"""The MinkUNet family, registered as the ``minkunet`` entry point of ``lidarseg.models``."""
