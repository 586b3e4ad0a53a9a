"""The preset-driven pipeline: registration, random choice, probabilities, mixing draws, seeded loaders."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from aughelpers import TAG, origin, tagged

from lidarseg_cli.augmentations import BUILTIN_AUGMENTATIONS, build_augmented, build_pipeline
from lidarseg_cli.augmentations.base import Scan
from lidarseg_cli.augmentations.dataset import AugmentedDataset
from lidarseg_cli.augmentations.lasermix import LaserMix
from lidarseg_cli.augmentations.pipeline import Pipeline, Step
from lidarseg_cli.config.presets import resolve
from lidarseg_cli.data.loader import make_loader
from lidarseg_cli.datasets.semantickitti import INFO
from lidarseg_cli.errors import ConfigError
from lidarseg_cli.plugins import PluginRegistry

MIX_PRESETS = ["minkunet-34-w32-mix", "spvcnn-w32-mix", "cylinder3d-mix", "polarnet-mix", "cenet-mix", "frnet-mix"]


class ListDataset(torch.utils.data.Dataset):
    """Tagged, subsampled real scans (fifth column = source scan * TAG + index)."""

    info = INFO

    def __init__(self, scans: list[Scan], step: int = 4) -> None:
        self.items = []
        for i, s in enumerate(scans):
            t = tagged(Scan(s.points[::step], s.labels[::step], s.instance[::step]), i)
            self.items.append({"points": t.points, "labels": t.labels, "instance": t.instance, "scan_id": f"00/{i}"})

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> dict:
        return self.items[i]


def test_every_builtin_is_registered_and_builds() -> None:
    registry = PluginRegistry(warn=False)
    assert set(BUILTIN_AUGMENTATIONS) <= set(registry.names("augmentations"))
    for name in BUILTIN_AUGMENTATIONS:
        pipe = build_pipeline([{"name": name}], dataset="semantickitti", registry=registry)
        assert callable(pipe.steps[0].transform)


@pytest.mark.parametrize("name", MIX_PRESETS)
def test_mix_presets_resolve_and_build(name) -> None:
    cfg = resolve(name).config  # checks every plugin name (model family, augmentations) is installed
    registry = PluginRegistry(warn=False)
    for aug_names in (registry.names("augmentations"),):
        for aug in cfg.augmentations:
            names = [c.name for c in aug.choices] if aug.name == "random_choice" else [aug.name]
            assert set(names) <= set(aug_names)
    pipe = build_pipeline(cfg.augmentations, dataset=cfg.dataset.name)
    assert pipe.mixes
    rotate = next(s for s in pipe.steps if s.name == "rotate").transform
    assert rotate.angle_range == pytest.approx((0.0, 2 * np.pi))
    if cfg.model.family in ("cenet", "frnet"):
        assert pipe.names()[0] == "frustummix" and pipe.names()[-1] == "range_interpolation"
    else:
        choice = pipe.steps[0]
        assert [c.name for c in choice.choices] == ["lasermix", "polarmix"] and choice.weights == (0.5, 0.5)


def test_dataset_name_sets_sensor_defaults() -> None:
    pipe = build_pipeline([{"name": "lasermix"}], dataset="nuscenes")
    assert pipe.steps[0].transform.pitch_range == pytest.approx((np.radians(-30), np.radians(10)))
    pipe = build_pipeline([{"name": "lasermix", "params": {"dataset": "semantickitti"}}], dataset="nuscenes")
    assert pipe.steps[0].transform.pitch_range == pytest.approx((np.radians(-25), np.radians(3)))


def test_bad_params_and_unknown_names_are_config_errors() -> None:
    with pytest.raises(ConfigError, match="lasermix"):
        build_pipeline([{"name": "lasermix", "params": {"num_area": 3}}])
    with pytest.raises(ConfigError):
        build_pipeline([{"name": "no-such-augmentation"}])
    with pytest.raises(ConfigError):
        build_pipeline([{"name": "random_choice", "choices": [{"name": "flip"}], "weights": [0.0]}])


def test_probability_and_random_choice(scans) -> None:
    a, b = tagged(scans[0], 0), tagged(scans[1], 1)
    rng = np.random.default_rng(0)
    never = build_pipeline([{"name": "lasermix", "p": 0.0}])
    out = never(a, rng, lambda r: b)
    assert out is a
    always_laser = build_pipeline(
        [{"name": "random_choice", "weights": [1.0, 0.0], "choices": [{"name": "lasermix"}, {"name": "polarmix"}]}]
    )
    for _ in range(5):
        out = always_laser(a, rng, lambda r: b)
        assert out.points.shape[0] < a.points.shape[0] + b.points.shape[0] // 2  # no paste: a band mix
        assert (origin(out.points)[0] == 1).any()
    half = build_pipeline([{"name": "flip", "p": 0.5, "params": {"p_x": 1.0, "p_y": 0.0}}])
    flipped = [bool(half(a, rng).points[0, 0] == -a.points[0, 0]) for _ in range(400)]
    assert 0.42 < np.mean(flipped) < 0.58


def test_mixing_without_a_second_scan_is_an_error(scans) -> None:
    with pytest.raises(ConfigError, match="second scan"):
        Pipeline((Step("lasermix", 1.0, LaserMix()),))(scans[0], np.random.default_rng(0))


def test_third_party_transform_contract(scans) -> None:
    jitter = pytest.importorskip("lidarseg_example.augmentations").Jitter
    pipe = Pipeline((Step("jitter", 1.0, jitter(sigma=0.01)), Step("lasermix", 1.0, LaserMix())))
    a, b = tagged(scans[0], 0), tagged(scans[1], 1)
    out = pipe(a, np.random.default_rng(0), lambda r: b)
    assert (origin(out.points)[0] == 1).any() and out.points.shape[1] == 5


def _epoch(dataset, seed: int, workers: int) -> list[np.ndarray]:
    loader = make_loader(dataset, batch_size=1, shuffle=True, seed=seed, num_workers=workers)
    return [(b.points.numpy().copy(), b.labels.numpy().copy(), b.meta[0]["mixed_with"]) for b in loader]


@pytest.mark.parametrize("workers", [0, 2])
def test_augmented_loader_is_reproducible_and_mixes_other_scans(scans, workers) -> None:
    cfg = resolve("minkunet-34-w32-mix", check_plugins=False).config
    dataset = build_augmented(ListDataset(scans), cfg.augmentations)
    assert isinstance(dataset, AugmentedDataset) and dataset.info is INFO
    first, second = _epoch(dataset, 5, workers), _epoch(dataset, 5, workers)
    other = _epoch(dataset, 6, workers)
    for (p1, l1, m1), (p2, l2, m2) in zip(first, second, strict=True):
        np.testing.assert_array_equal(p1, p2)
        np.testing.assert_array_equal(l1, l2)
        assert m1 == m2
    assert any(
        p1.shape != p3.shape or not np.array_equal(p1, p3) for (p1, _, _), (p3, _, _) in zip(first, other, strict=True)
    )
    for points, labels, mixed in first:
        src = (points[:, 4] // TAG).astype(int)
        own = {int(s) for s in np.unique(src)}
        assert len(mixed) == 1 and labels.shape[0] == points.shape[0]
        assert len(own) == 2, "a LaserMix / PolarMix item holds points of two different scans"


def test_no_augmentations_leave_the_dataset_unchanged(scans) -> None:
    ds = ListDataset(scans)
    assert build_augmented(ds, []) is ds
