"""Memory limits for huge scans: tiled / chunked inference equals one pass; the training voxel cap holds."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from helpers import KITTI_SEQ, kitti_scan

from lidarseg_cli.backends.native import backend as native
from lidarseg_cli.config.schema import EvalConfig
from lidarseg_cli.data.batch import PointBatch
from lidarseg_cli.engine.chunking import (
    minkunet_tiles,
    plan_tiles,
    receptive_field,
    spvcnn_tiles,
    supports_chunking,
)
from lidarseg_cli.engine.evaluation import forward_logits, predict
from lidarseg_cli.errors import ConfigError
from lidarseg_cli.models import create_model
from lidarseg_cli.models.cylinder3d import Cylinder3D
from lidarseg_cli.transforms.grids import CYLINDER3D_GRID, CylindricalGrid

REPO = Path(__file__).resolve().parents[2]
VELODYNE = KITTI_SEQ / "velodyne"
CPU = torch.device("cpu")


def real_points(index: int, keep: float = 1.0, seed: int = 0) -> torch.Tensor:
    """Scan ``index`` of the real SemanticKITTI sequence, a random ``keep`` fraction of its points."""
    points = np.fromfile(kitti_scan(index), dtype=np.float32).reshape(-1, 4)
    if keep < 1.0:
        rng = np.random.default_rng(seed)
        points = points[np.sort(rng.choice(len(points), int(len(points) * keep), replace=False))]
    return torch.from_numpy(np.ascontiguousarray(points))


def one_scan(points: torch.Tensor, labels: torch.Tensor | None = None) -> PointBatch:
    return PointBatch(points, torch.tensor([0, points.shape[0]]), labels)


def windows_seen(model: torch.nn.Module, method: str) -> list[int]:
    """Record the voxel count of every network pass of ``model.<method>``."""
    seen: list[int] = []
    inner = getattr(model, method)

    def recording(*args: Any, **kwargs: Any) -> torch.Tensor:
        seen.append(args[-1].num_voxels)
        return inner(*args, **kwargs)

    setattr(model, method, recording)
    return seen


def far_reaching(model: torch.nn.Module) -> torch.nn.Module:
    """Positive sparse-conv weights: distant inputs add up instead of cancelling (random weights make
    the influence of a voxel 1 m away ~1e-8, too small for a test to see a short overlap)."""
    with torch.no_grad():
        for p in model.parameters():
            if p.ndim == 3:  # [K, C_in, C_out]
                p.copy_(p.abs() * 2 / p.shape[0] ** 0.5)
    return model.eval()


def relative_error(a: torch.Tensor, b: torch.Tensor) -> float:
    """The largest element-wise relative difference (denominators below 1e-6 of the largest |b| clamped)."""
    scale = b.abs().clamp_min(float(b.abs().max()) * 1e-6)
    return float(((a - b).abs() / scale).max())


def assert_tiles_reproduce(
    tiles: Callable[[float | None], Iterator[tuple[torch.Tensor, torch.Tensor]]],
    reference: torch.Tensor,
    passes: list[int],
    cap: int,
) -> None:
    """``tiles(overlap)`` (ids, logits) pieces: the receptive-field overlap gives ``reference`` exactly,
    a 4 m overlap does not; every run made several passes of at most ``cap`` voxels."""
    for overlap, close in ((None, True), (4.0, False)):
        tiled = torch.full_like(reference, float("nan"))
        for index, logits in tiles(overlap):
            tiled[index] = logits
        assert len(passes) >= 2 and max(passes) <= cap
        error = relative_error(tiled, reference)
        # exact: every voxel's receptive field is in its pass; a quarter of it: border voxels miss inputs
        assert error < 1e-6 if close else error > 1e-3, (overlap, error)
        passes.clear()


def test_tile_plan_covers_every_voxel_once_within_the_cap() -> None:
    rng = np.random.default_rng(0)
    cells = np.concatenate([rng.integers(0, 40, (20_000, 2)), rng.normal(20, 3, (20_000, 2)).clip(0, 39).astype(int)])
    tiles = plan_tiles(cells, 12_000, halo=2)
    assert len(tiles) > 3 and all(t.voxels <= 12_000 for t in tiles)
    owner = np.zeros(len(cells), dtype=int)
    for tile in tiles:
        a0, a1, b0, b1 = tile.core
        w0, w1, v0, v1 = tile.window
        assert w0 == max(a0 - 2, 0) and w1 == min(a1 + 2, 40) and v0 == max(b0 - 2, 0) and v1 == min(b1 + 2, 40)
        inside = (cells[:, 0] >= w0) & (cells[:, 0] < w1) & (cells[:, 1] >= v0) & (cells[:, 1] < v1)
        assert int(inside.sum()) == tile.voxels
        owner += (cells[:, 0] >= a0) & (cells[:, 0] < a1) & (cells[:, 1] >= b0) & (cells[:, 1] < b1)
    assert bool((owner == 1).all())
    with pytest.raises(ConfigError, match=r"eval\.max_voxels = 500 cannot be met"):
        plan_tiles(cells, 500, halo=2)  # the densest cell's window alone holds more


def test_exact_tiles_reproduce_the_one_pass_minkunet_logits() -> None:
    torch.manual_seed(0)
    model = create_model("minkunet", "18-w16", num_classes=19, voxel_size=0.05, backend=native)
    assert receptive_field(model) == 302  # 15.1 m at the preset's 5 cm
    far_reaching(model)
    batch = one_scan(real_points(0, keep=0.3))
    with torch.inference_mode():
        voxels = model.voxelize(batch)
        reference = model.forward_voxels(batch.points, voxels)
        cap = int(voxels.num_voxels * 0.9)
        passes = windows_seen(model, "forward_voxels")
        assert_tiles_reproduce(lambda o: minkunet_tiles(model, voxels, batch.points, cap, o), reference, passes, cap)
        assert cap < voxels.num_voxels


def test_exact_tiles_reproduce_the_one_pass_spvcnn_logits() -> None:
    torch.manual_seed(0)
    model = far_reaching(create_model("spvcnn", "w16", num_classes=19, voxel_size=0.05, backend=native))
    batch = one_scan(real_points(1, keep=0.2))
    with torch.inference_mode():
        voxels = model.voxelize(batch)
        reference = model.forward_points(batch.points, batch.batch_index, voxels)
        cap = int(voxels.num_voxels * 0.9)
        passes = windows_seen(model, "forward_points")
        assert_tiles_reproduce(lambda o: spvcnn_tiles(model, voxels, batch.points, cap, o), reference, passes, cap)


def test_predict_takes_the_bounded_path_with_the_one_pass_predictions() -> None:
    torch.manual_seed(0)
    model = create_model("minkunet", "18-w16", num_classes=19, voxel_size=0.05, backend=native).eval()
    assert supports_chunking(model)
    scans = [real_points(0, keep=0.15, seed=1), real_points(2, keep=0.15, seed=2)]
    points = torch.cat(scans)
    batch = PointBatch(points, torch.tensor([0, scans[0].shape[0], points.shape[0]]))
    plain = forward_logits(model, batch, CPU).argmax(dim=1)
    assert torch.equal(predict(model, batch, CPU), plain)  # voxel-level argmax, scan by scan
    # with a voxel cap: the tiles' argmax, whatever the overlap (here an approximate 1 m)
    limits = EvalConfig(max_voxels=8_000, tile_overlap=1.0)
    tiled = predict(model, batch, CPU, limits=limits)
    expected = torch.empty_like(plain)
    with torch.inference_mode():
        for b, scan_points in enumerate(scans):
            voxels = model.voxelize(one_scan(scan_points))
            voxel_pred = torch.full((voxels.num_voxels,), -1)
            for index, logits in minkunet_tiles(model, voxels, scan_points, 8_000, 1.0):
                voxel_pred[index] = logits.argmax(dim=1)
            expected[batch.scan(b)] = voxel_pred[voxels.inverse]
    assert bool((expected >= 0).all()) and torch.equal(tiled, expected)
    assert float((tiled == plain).float().mean()) > 0.99


def test_cylinder3d_point_encoder_in_chunks_gives_the_same_predictions() -> None:
    torch.manual_seed(0)
    model = create_model("cylinder3d", "base", num_classes=19, grid_size=[96, 72, 12], backend=native).eval()
    batch = one_scan(real_points(0, keep=0.1))
    sizes: list[int] = []
    model.encoder.mlp.register_forward_hook(lambda m, args, out: sizes.append(int(args[0].shape[0])))
    plain = forward_logits(model, batch, CPU).argmax(dim=1)
    sizes.clear()
    chunked = predict(model, batch, CPU, limits=EvalConfig(max_points=3_000))
    assert len(sizes) == -(-batch.points.shape[0] // 3_000) and max(sizes) <= 3_000
    assert torch.equal(chunked, plain)  # the per-cell max does not depend on the chunking


def _aggregated(sweeps: int, seed: int) -> torch.Tensor:
    """``sweeps`` real scans, each rotated and shifted at random: an aggregated multi-sweep scan."""
    rng = np.random.default_rng(seed)
    parts = []
    for i in range(sweeps):
        p = real_points(i % 3).numpy().copy()
        angle = rng.uniform(-np.pi, np.pi)
        rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]], dtype=np.float32)
        p[:, :2] = p[:, :2] @ rot.T + rng.uniform(-3, 3, 2).astype(np.float32)
        parts.append(p)
    return torch.from_numpy(np.concatenate(parts))


@pytest.mark.parametrize(
    ("family", "variant", "options"),
    [
        ("minkunet", "18-w16", {"voxel_size": 0.05}),
        ("spvcnn", "w16", {"voxel_size": 0.05}),
        ("cylinder3d", "base", {}),
    ],
)
def test_the_training_voxel_cap_bounds_every_scan_of_a_huge_batch(
    family: str, variant: str, options: dict[str, Any]
) -> None:
    torch.manual_seed(0)
    cap = 4_000
    if family == "cylinder3d":  # the real network at a quarter of its width (the cap lives in the segmentor)
        grid = CylindricalGrid((240, 180, 16), CYLINDER3D_GRID.min_bound, CYLINDER3D_GRID.max_bound)
        model: torch.nn.Module = Cylinder3D(19, grid=grid, base=8, max_voxels=cap, backend=native)
    else:
        model = create_model(family, variant, num_classes=19, max_voxels=cap, backend=native, **options)
    model.train()
    scans = [_aggregated(4, seed=0), _aggregated(4, seed=1)]  # ~500k points each
    points = torch.cat(scans)
    labels = torch.randint(0, 19, (points.shape[0],))
    batch = PointBatch(points, torch.tensor([0, scans[0].shape[0], points.shape[0]]), labels)
    sites: list[torch.Tensor] = []
    inner = native.sparse_tensor

    def recording(coords: torch.Tensor, feats: torch.Tensor, *args: Any) -> Any:
        sites.append(coords[:, 0].clone())
        return inner(coords, feats, *args)

    voxels = model.voxelize(batch)
    full = torch.bincount((voxels[0] if isinstance(voxels, tuple) else voxels).coords[:, 0].long())
    assert int(full.min()) > 10 * cap  # the uncapped grid is far larger
    native.sparse_tensor = recording  # type: ignore[method-assign]
    try:
        loss = model.training_loss(batch)
    finally:
        del native.sparse_tensor
    assert len(sites) == 1 and torch.bincount(sites[0].long()).tolist() == [cap, cap]
    assert bool(torch.isfinite(loss))


def test_a_plugin_model_that_declares_tiling_gets_tiled_inference_equal_to_one_pass() -> None:
    """The example plugin's ``tinyvoxel`` net declares a TilingSpec: predict() tiles it like a built-in."""
    from lidarseg_example.models import voxel_family  # the plugin's family object, as its entry point names it

    torch.manual_seed(0)
    model = far_reaching(voxel_family.create("base", num_classes=19, voxel_size=0.1, backend=native))
    assert supports_chunking(model) and receptive_field(model) == 2
    batch = one_scan(real_points(0, keep=0.5))
    plain = forward_logits(model, batch, CPU).argmax(dim=1)
    voxels = model.voxelize(batch)
    cap = int(voxels.num_voxels * 0.6)
    passes = windows_seen(model, "forward_voxels")
    tiled = predict(model, batch, CPU, limits=EvalConfig(max_voxels=cap))
    assert len(passes) >= 2 and max(passes) <= cap  # the one-pass reference ran before the recording
    assert torch.equal(tiled, plain)
