"""SemanticKITTI reader: label maps, colours, splits, the real sample, and every bad-input case."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from datahelpers import make_layout

from lidarseg_cli.config.schema import DatasetConfig
from lidarseg_cli.data.batch import IGNORE_INDEX
from lidarseg_cli.datasets import base
from lidarseg_cli.datasets.base import ScanRef, read_kitti_scan
from lidarseg_cli.datasets.semantickitti import INFO, RAW_IDS, check_root, dataset, list_kitti_scans
from lidarseg_cli.errors import DataError


def test_ignore_index_matches_batch() -> None:
    assert base.IGNORE_INDEX == IGNORE_INDEX == INFO.ignore_index


def test_label_map() -> None:
    lut = INFO.raw_to_train
    assert lut.shape == (65536,) and lut.dtype == np.uint8
    assert INFO.num_classes == 19 and len(INFO.class_names) == 19
    expect = {
        10: 0,
        252: 0,
        11: 1,
        15: 2,
        18: 3,
        258: 3,
        13: 4,
        16: 4,
        20: 4,
        256: 4,
        257: 4,
        259: 4,
        30: 5,
        254: 5,
        31: 6,
        253: 6,
        32: 7,
        255: 7,
        40: 8,
        60: 8,
        44: 9,
        48: 10,
        49: 11,
        50: 12,
        51: 13,
        70: 14,
        71: 15,
        72: 16,
        80: 17,
        81: 18,
    }
    for raw, train in expect.items():
        assert lut[raw] == train, raw
    for raw in (0, 1, 52, 99, 2, 100, 251, 260, 300, 1000, 65535):
        assert lut[raw] == IGNORE_INDEX, raw
    assert int((lut != IGNORE_INDEX).sum()) == sum(len(v) for v in RAW_IDS.values()) == len(expect)
    # instance bits never change the class
    words = np.array([(7 << 16) | 10, (65535 << 16) | 81, (3 << 16) | 5], dtype=np.uint32)
    assert INFO.map_labels(words).tolist() == [0, 18, IGNORE_INDEX]


def test_inverse_map_and_palette() -> None:
    inv = INFO.train_to_raw
    assert inv.tolist() == [10, 11, 15, 18, 20, 30, 31, 32, 40, 44, 48, 49, 50, 51, 70, 71, 72, 80, 81]
    assert (INFO.raw_to_train[inv] == np.arange(19)).all()
    assert INFO.palette.shape == (19, 3) and INFO.palette.dtype == np.uint8
    assert INFO.palette[0].tolist() == [100, 150, 245]  # car: BGR (245, 150, 100) in the devkit
    assert INFO.palette[8].tolist() == [255, 0, 255]  # road
    assert INFO.palette[14].tolist() == [0, 175, 0]  # vegetation
    assert len({tuple(c) for c in INFO.palette.tolist()}) == 19
    assert INFO.miou_convention == "semantickitti" and INFO.api_version == 1
    assert INFO.default_splits["val"] == ("08",) and "08" not in INFO.default_splits["train"]
    assert len(INFO.default_splits["train"]) == 10 and len(INFO.default_splits["test"]) == 11


def test_real_scan_histogram(kitti_root: Path) -> None:
    refs = list_kitti_scans(kitti_root, ["00"])
    assert [r.scan_id for r in refs] == ["00/000000", "00/000001", "00/000002"]
    scan = read_kitti_scan(refs[0])
    assert scan.points.shape == (124668, 4) and scan.points.dtype == np.float32
    raw = scan.raw
    assert raw is not None
    sem = raw & 0xFFFF
    hist = dict(zip(*np.unique(sem, return_counts=True), strict=True))
    assert hist[40] == 34228 and hist[60] == 1053 and hist[255] == 88 and hist[10] == 4234
    train = INFO.map_labels(raw)
    assert (train == 8).sum() == 34228 + 1053  # lane marks are road
    assert (train == 7).sum() == 88  # moving-motorcyclist
    assert (train == IGNORE_INDEX).sum() == 2184 + 4 + 1471 + 1227
    inst = raw >> 16
    assert inst[sem == 10].max() > 0 and (inst[sem == 40] == 0).all()
    assert scan.points.tobytes() == (refs[0].points.read_bytes())


def test_splits_configurable(kitti_root: Path) -> None:
    cfg = DatasetConfig(name="semantickitti", root=str(kitti_root), splits={"train": ["00"], "val": ["00"]})
    assert len(dataset.list_scans(cfg, "train")) == 3
    assert len(dataset.list_scans(cfg, "val")) == 3
    with pytest.raises(DataError, match="no split 'test'"):
        dataset.list_scans(cfg, "test")
    official = DatasetConfig(name="semantickitti", root=str(kitti_root))
    with pytest.raises(DataError, match=r"sequence 01 of split train is missing.*available sequences: 00"):
        dataset.list_scans(official, "train")


def _pts(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(n, 4)).astype(np.float32)


def test_unlabelled_test_split_loads(tmp_path: Path) -> None:
    pts = _pts(10)
    make_layout(tmp_path, "11", {"000000": (pts.tobytes(), None)})
    cfg = DatasetConfig(name="semantickitti", root=str(tmp_path), splits={"test": ["11"]}, cache=False)
    src = dataset.open(cfg, "test")
    item = src[0]
    assert item["labels"] is None and item["instance"] is None
    assert np.array_equal(item["points"], pts) and item["scan_id"] == "11/000000"


def test_mixed_labelled_split_rejected(tmp_path: Path) -> None:
    p = _pts(4)
    make_layout(tmp_path, "00", {"000000": (p.tobytes(), np.zeros(4, np.uint32).tobytes())})
    make_layout(tmp_path, "01", {"000000": (p.tobytes(), None)})
    with pytest.raises(DataError, match="mixes labelled and unlabelled"):
        list_kitti_scans(tmp_path, ["00", "01"], split="train")


@pytest.mark.parametrize(
    ("pts", "lab", "match"),
    [
        (b"\x00" * 18, None, "not a multiple of 16"),
        (b"", None, "is empty"),
        (np.array([[0, 0, np.nan, 1]], np.float32).tobytes(), None, "NaN or infinite"),
        (np.array([[0, 0, 1, 1], [np.inf, 0, 0, 0]], np.float32).tobytes(), None, "NaN or infinite"),
        (np.zeros((5, 4), np.float32).tobytes(), np.zeros(4, np.uint32).tobytes(), "has 4 labels but scan"),
        (np.zeros((5, 4), np.float32).tobytes(), b"\x00" * 21, "has 5.25 labels"),
    ],
)
def test_bad_scan_files(tmp_path: Path, pts: bytes, lab: bytes | None, match: str) -> None:
    make_layout(tmp_path, "00", {"000000": (pts, lab)})
    ref = ScanRef(
        "00/000000",
        tmp_path / "sequences/00/velodyne/000000.bin",
        None if lab is None else tmp_path / "sequences/00/labels/000000.label",
    )
    with pytest.raises(DataError, match=match) as exc:
        read_kitti_scan(ref)
    line = exc.value.one_line()
    assert "\n" not in line and "000000" in line and exc.value.hint


def test_missing_label_file(tmp_path: Path) -> None:
    p = _pts(3)
    make_layout(
        tmp_path, "00", {"000000": (p.tobytes(), np.zeros(3, np.uint32).tobytes()), "000001": (p.tobytes(), None)}
    )
    refs = list_kitti_scans(tmp_path, ["00"])
    with pytest.raises(DataError, match=r"label file .*000001\.label is missing"):
        read_kitti_scan(refs[1])


def test_bad_roots(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(DataError, match="does not exist"):
        check_root(tmp_path / "nope")
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "readme.txt").write_text("x")
    with pytest.raises(DataError, match=r"has no sequences/ directory \(found: readme.txt\)"):
        check_root(tmp_path / "data")
    make_layout(tmp_path / "kitti", "00", {"000000": (_pts(2).tobytes(), None)})
    with pytest.raises(DataError, match="single sequence directory") as exc:
        check_root(tmp_path / "kitti" / "sequences" / "00")
    assert str(tmp_path / "kitti") in exc.value.one_line()
    with pytest.raises(DataError, match="sequences/ folder itself"):
        check_root(tmp_path / "kitti" / "sequences")
    (tmp_path / "empty").mkdir()
    monkeypatch.chdir(tmp_path / "empty")
    monkeypatch.delenv("LIDARSEG_DATA", raising=False)
    with pytest.raises(DataError, match=r"no semantickitti data found; looked at .*\./data/semantickitti"):
        dataset.resolve_root(DatasetConfig(name="semantickitti"))
    (tmp_path / "empty" / "data").symlink_to(tmp_path / "kitti" / "..")  # ./data/kitti is not ./data/semantickitti
    with pytest.raises(DataError, match="no semantickitti data found"):
        dataset.resolve_root(DatasetConfig(name="semantickitti"))
    monkeypatch.setenv("LIDARSEG_DATA", str(tmp_path))
    (tmp_path / "semantickitti").symlink_to(tmp_path / "kitti")
    assert dataset.resolve_root(DatasetConfig(name="semantickitti")) == tmp_path / "semantickitti"


def test_misnamed_velodyne_dir(tmp_path: Path) -> None:
    seq = tmp_path / "sequences" / "00" / "velodyne_points"
    seq.mkdir(parents=True)
    with pytest.raises(DataError, match=r"has no velodyne/ folder \(found: velodyne_points\)"):
        list_kitti_scans(tmp_path, ["00"])
    (tmp_path / "sequences" / "00" / "velodyne").mkdir()
    with pytest.raises(DataError, match=r"contains no \.bin scans"):
        list_kitti_scans(tmp_path, ["00"])
