"""Property-based fuzzing: the scan/label decoder and the preset loader raise only LidarsegError subclasses."""

from __future__ import annotations

import contextlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lidarseg_cli.config.presets import parse_override, resolve, validate
from lidarseg_cli.datasets.base import ScanRef, decode_kitti_scan
from lidarseg_cli.errors import LidarsegError
from lidarseg_cli.plugins import PluginRegistry

REF = ScanRef("00/000000", Path("velodyne/000000.bin"), Path("labels/000000.label"))
FAST = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
REGISTRY = PluginRegistry()
"""The installed plugins, discovered once for every example (a new registry per resolve re-reads them all)."""


@FAST
@given(points=st.binary(max_size=256), labels=st.none() | st.binary(max_size=128))
def test_scan_and_label_bytes(points: bytes, labels: bytes | None) -> None:
    try:
        scan = decode_kitti_scan(REF, points, labels)
    except LidarsegError:
        return
    assert scan.points.shape == (len(points) // 16, 4) and np.isfinite(scan.points).all()
    assert scan.raw is None or scan.raw.shape == (scan.points.shape[0],)


@FAST
@given(
    values=st.lists(st.floats(allow_nan=True, allow_infinity=True, width=32), min_size=4, max_size=64),
    extra_labels=st.integers(-2, 2),
)
def test_structured_scans(values: list[float], extra_labels: int) -> None:
    n = len(values) // 4
    points = np.asarray(values[: n * 4], dtype=np.float32).tobytes()
    labels = np.zeros(max(0, n + extra_labels), dtype=np.uint32).tobytes()
    try:
        decode_kitti_scan(REF, points, labels)
    except LidarsegError:
        return
    assert extra_labels == 0 and np.isfinite(values[: n * 4]).all()


toml_scalars = st.one_of(
    st.integers(-(2**40), 2**40).map(str),
    st.floats(allow_nan=False).map(repr),
    st.booleans().map(lambda b: str(b).lower()),
    st.text(max_size=8).map(lambda t: '"' + t.replace("\\\\", "").replace('"', "") + '"'),
    st.just("[1, 2]"),
    st.just("{a = 1}"),
)
keys = st.sampled_from(
    ["model.family", "model.variant", "model.options", "dataset.voxel_size", "dataset.max_voxels", "train.lr",
     "train.batch_size", "train.betas", "train.schedule", "train.sync_bn", "eval.tta_flips", "backend.name",
     "augmentations", "nosuch.key", "train", "dataset.splits"]
)  # fmt: skip


@FAST
@given(sets=st.lists(st.tuples(keys, toml_scalars), max_size=4))
def test_preset_overrides(sets: list[tuple[str, str]]) -> None:
    with contextlib.suppress(LidarsegError):
        resolve("quickstart", [f"{k}={v}" for k, v in sets], registry=REGISTRY)


@FAST
@given(text=st.text(max_size=200))
def test_preset_files(tmp_path_factory: pytest.TempPathFactory, text: str) -> None:
    folder = tmp_path_factory.mktemp("p")
    path = folder / "fuzz.toml"
    path.write_text(text, encoding="utf-8")
    with contextlib.suppress(LidarsegError):
        resolve(str(path), registry=REGISTRY)


@FAST
@given(
    table=st.dictionaries(
        st.sampled_from(["model", "train", "dataset", "eval", "augmentations", "x"]),
        st.recursive(
            st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=5),
            lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner, max_size=3),
            max_leaves=8,
        ),
        max_size=4,
    )
)
def test_validate_any_table(table: dict) -> None:
    with contextlib.suppress(LidarsegError):
        validate(table, "fuzz")


@FAST
@given(text=st.text(max_size=40))
def test_parse_override(text: str) -> None:
    with contextlib.suppress(LidarsegError):
        parse_override(text)
