"""ScribbleKITTI: scribbles for training (unscribbled = ignore, no loss), full labels for validation."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import make_fake_distribution, run_cli

from lidarseg_cli.config.schema import DatasetConfig
from lidarseg_cli.datasets import scribblekitti, semantickitti
from lidarseg_cli.errors import DataError

KEEP = 0.08


@pytest.fixture
def scribble_root(kitti_root: Path, tmp_path: Path) -> Path:
    """Sequence 00 with scribbles/ (8 % of the real labels kept, the rest 0) and sequence 08 with full labels."""
    root = tmp_path / "kitti"
    rng = np.random.default_rng(0)
    src = kitti_root / "sequences" / "00"
    shutil.copytree(src / "velodyne", root / "sequences" / "00" / "velodyne")
    shutil.copytree(src / "velodyne", root / "sequences" / "08" / "velodyne")
    shutil.copytree(src / "labels", root / "sequences" / "08" / "labels")
    (root / "sequences" / "00" / "scribbles").mkdir()
    for label in sorted((src / "labels").glob("*.label")):
        raw = np.fromfile(label, dtype=np.uint32)
        keep = rng.random(raw.size) < KEEP
        np.where(keep, raw & 0xFFFF, 0).astype(np.uint32).tofile(root / "sequences" / "00" / "scribbles" / label.name)
    return root


def _cfg(root: Path, **kw) -> DatasetConfig:
    return DatasetConfig(name="scribblekitti", root=str(root), splits={"train": ["00"], "val": ["08"]}, **kw)


def test_train_reads_scribbles_val_reads_labels(scribble_root: Path) -> None:
    cfg = _cfg(scribble_root, cache=False)
    train = scribblekitti.dataset.open(cfg, "train")
    val = scribblekitti.dataset.open(cfg, "val")
    assert len(train) == 3 and len(val) == 3
    for i in range(3):
        scribble = np.fromfile(scribble_root / "sequences/00/scribbles" / f"{i:06d}.label", dtype=np.uint32)
        full = np.fromfile(scribble_root / "sequences/08/labels" / f"{i:06d}.label", dtype=np.uint32)
        t, v = train[i], val[i]
        assert np.all(t["labels"][scribble == 0] == 255)
        np.testing.assert_array_equal(
            t["labels"][scribble != 0], semantickitti.INFO.map_labels(scribble[scribble != 0])
        )
        np.testing.assert_array_equal(v["labels"], semantickitti.INFO.map_labels(full))
        assert 0.06 < float((scribble != 0).mean()) < 0.10
        assert (v["labels"] != 255).mean() > 0.9


def test_unscribbled_points_give_no_gradient(scribble_root: Path) -> None:
    from lidarseg_cli.models.minkunet import minkunet18_w16

    item = scribblekitti.dataset.open(_cfg(scribble_root, cache=False), "train")[0]
    labels = torch.from_numpy(item["labels"])
    model = minkunet18_w16(num_classes=scribblekitti.INFO.num_classes)
    logits = torch.randn(labels.numel(), scribblekitti.INFO.num_classes, requires_grad=True)
    model.loss(logits, labels).backward()
    grad = logits.grad
    assert grad is not None
    unscribbled = labels == 255
    assert int(unscribbled.sum()) > 0.85 * labels.numel()
    assert torch.count_nonzero(grad[unscribbled]) == 0
    assert bool((grad[~unscribbled].abs().sum(dim=1) > 0).all())


def test_missing_scribbles_is_an_error(scribble_root: Path) -> None:
    shutil.rmtree(scribble_root / "sequences/00/scribbles")
    with pytest.raises(DataError, match="has no scribbles/ folder") as exc:
        scribblekitti.dataset.list_scans(_cfg(scribble_root), "train")
    assert "\n" not in str(exc.value)


def test_prepare_prints_labelled_fraction(scribble_root: Path, tmp_path: Path) -> None:
    site = tmp_path / "site"
    make_fake_distribution(
        site,
        "skitti-plugin",
        "0.1",
        {"lidarseg.datasets": {"scribblekitti": "lidarseg_cli.datasets.scribblekitti:dataset"}},
    )
    env = {"PYTHONPATH": str(site), "LIDARSEG_CACHE_DIR": str(tmp_path / "cache")}
    args = ("prepare", "scribblekitti", "--root", str(scribble_root), "--split", "train", "--sequences", "00",
            "--split", "val", "--sequences", "08", "-j", "1")  # fmt: skip
    proc = run_cli(*args, "--json", env=env)
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    train, val = doc["splits"]
    scribbled = sum(
        int(np.count_nonzero(np.fromfile(p, dtype=np.uint32)))
        for p in sorted((scribble_root / "sequences/00/scribbles").glob("*.label"))
    )
    assert train["label_stats"]["kind"] == "scribbles" and val["label_stats"]["kind"] == "labels"
    assert train["label_stats"]["scribbled_points"] == scribbled
    assert train["label_stats"]["scribbled_fraction"] == pytest.approx(scribbled / train["points"])
    assert 0.06 < train["label_stats"]["scribbled_fraction"] < 0.10 < val["label_stats"]["scribbled_fraction"]
    assert train["label_stats"]["trainable_points"] <= scribbled
    human = run_cli(*args, env=env)
    assert human.returncode == 0, human.stderr
    assert "scribbles: 8." in human.stdout or "scribbles: 7." in human.stdout
    assert "of points labelled" in human.stdout
    # the cached training split is the scribbled one
    cfg = _cfg(scribble_root, cache_dir=str(tmp_path / "cache"))
    src = scribblekitti.dataset.open(cfg, "train")
    assert type(src).__name__ == "CacheSource"
    assert float((src[0]["labels"] != 255).mean()) < 0.10
