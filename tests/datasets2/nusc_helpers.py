"""Build small nuScenes dataroots in the official layout (all 13 tables + lidarseg) from the real sample scan."""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import NoReturn

import numpy as np
import pytest
from helpers import NUSCENES_SAMPLE

from lidarseg_cli.datasets.nuscenes import FINE_CLASS_NAMES, TABLES

NUSC_SAMPLE = NUSCENES_SAMPLE
REAL_TOKEN = "5f6c1e0a0c3b444b97e78d2aa3fa34d2"


def real_scan() -> tuple[Path, Path]:
    """(pcd.bin, lidarseg.bin) of the real sample scan."""
    pcds = sorted((NUSC_SAMPLE / "samples" / "LIDAR_TOP").glob("*.pcd.bin"))
    label = NUSC_SAMPLE / "lidarseg" / "v1.0-trainval" / f"{REAL_TOKEN}_lidarseg.bin"
    return pcds[0], label


@dataclass
class Dataroot:
    """A generated dataroot: its path, version and the expected key-frame scans per scene."""

    root: Path
    version: str
    scenes: dict[str, list[str]] = field(default_factory=dict)  # scene name -> key-frame sd tokens, in time order
    points: dict[str, np.ndarray] = field(default_factory=dict)  # sd token -> float32 [N, 5]
    fine: dict[str, np.ndarray] = field(default_factory=dict)  # sd token -> uint8 [N]


def make_dataroot(
    root: Path,
    version: str,
    scenes: list[str],
    *,
    samples: int = 2,
    labelled: bool = True,
    seed: int = 0,
    fine_ids: list[int] | None = None,
    points: tuple[int, int] = (25, 60),
    labeller: Callable[[np.ndarray], np.ndarray] | None = None,
) -> Dataroot:
    """Write ``root`` with ``scenes`` of ``samples`` key frames each (the first one is the real scan).

    Besides the key-frame LIDAR_TOP data every sample has a CAM_FRONT key frame and a LIDAR_TOP sweep
    (non-key frame), which the readers must skip. Generated scans have ``points`` (low, high) points
    drawn around the real scan's; their labels draw from ``fine_ids`` (default: all 32), or are
    ``labeller(points [n, 5]) -> fine ids`` (learnable, geometric labels).
    """
    rng = np.random.default_rng(seed)
    real_pcd, real_label = real_scan()
    real_pts = np.fromfile(real_pcd, dtype=np.float32).reshape(-1, 5)
    real_fine = np.fromfile(real_label, dtype=np.uint8)
    tok = iter(f"{i:032x}" for i in rng.choice(1 << 60, size=10_000, replace=False))
    out = Dataroot(root=root, version=version)
    tables: dict[str, list[dict]] = {t: [] for t in TABLES}
    lidarseg: list[dict] = []
    log_token, map_token = next(tok), next(tok)
    tables["log"].append({"token": log_token, "logfile": "n015-2018-08-02-17-16-37+0800", "vehicle": "n015",
                          "date_captured": "2018-08-02", "location": "singapore-onenorth"})  # fmt: skip
    (root / "maps").mkdir(parents=True)
    (root / "maps" / f"{map_token}.png").write_bytes(b"")
    tables["map"].append({"token": map_token, "log_tokens": [log_token], "category": "semantic_prior",
                          "filename": f"maps/{map_token}.png"})  # fmt: skip
    for i, name in enumerate(FINE_CLASS_NAMES):
        tables["category"].append({"token": next(tok), "name": name, "description": name, "index": i})
    sensors = {}
    for channel, modality in (("LIDAR_TOP", "lidar"), ("CAM_FRONT", "camera")):
        st, ct = next(tok), next(tok)
        tables["sensor"].append({"token": st, "channel": channel, "modality": modality})
        tables["calibrated_sensor"].append({"token": ct, "sensor_token": st, "translation": [0.0, 0.0, 1.8],
                                            "rotation": [1.0, 0.0, 0.0, 0.0], "camera_intrinsic": []})  # fmt: skip
        sensors[channel] = ct
    t = 1_533_201_470_000_000
    first = True
    for scene_name in scenes:
        scene_token = next(tok)
        sample_tokens = [next(tok) for _ in range(samples)]
        out.scenes[scene_name] = []
        for k, sample_token in enumerate(sample_tokens):
            t += 500_000
            tables["sample"].append({"token": sample_token, "timestamp": t, "scene_token": scene_token,
                                     "prev": sample_tokens[k - 1] if k else "",
                                     "next": sample_tokens[k + 1] if k + 1 < samples else ""})  # fmt: skip
            if first:
                sd, pts, fine, fname = REAL_TOKEN, real_pts, real_fine, f"samples/LIDAR_TOP/{real_pcd.name}"
                first = False
            else:
                sd = next(tok)
                n = int(rng.integers(*points))
                pts = real_pts[rng.integers(0, len(real_pts), n)] + rng.normal(0, 0.05, (n, 5)).astype(np.float32)
                pts[:, 3] = rng.integers(0, 256, n)
                pts[:, 4] = rng.integers(0, 32, n)
                if labeller is not None:
                    fine = np.asarray(labeller(pts), dtype=np.uint8)
                else:
                    fine = rng.choice(np.asarray(fine_ids if fine_ids else range(32)), n).astype(np.uint8)
                fname = f"samples/LIDAR_TOP/n015-2018-08-02__LIDAR_TOP__{t}.pcd.bin"
            pts = np.ascontiguousarray(pts, dtype=np.float32)
            (root / fname).parent.mkdir(parents=True, exist_ok=True)
            pts.tofile(root / fname)
            out.scenes[scene_name].append(sd)
            out.points[sd], out.fine[sd] = pts, fine
            # key-frame lidar + camera, and a lidar sweep just before the key frame
            for token, cal, filename, key, ts in (
                (sd, sensors["LIDAR_TOP"], fname, True, t),
                (next(tok), sensors["CAM_FRONT"], f"samples/CAM_FRONT/{t}.jpg", True, t + 1),
                (next(tok), sensors["LIDAR_TOP"], f"sweeps/LIDAR_TOP/{t - 50_000}.pcd.bin", False, t - 50_000),
            ):
                pose = next(tok)
                tables["ego_pose"].append({"token": pose, "timestamp": ts, "rotation": [1.0, 0.0, 0.0, 0.0],
                                           "translation": [0.0, 0.0, 0.0]})  # fmt: skip
                tables["sample_data"].append({
                    "token": token, "sample_token": sample_token, "ego_pose_token": pose,
                    "calibrated_sensor_token": cal, "timestamp": ts, "fileformat": filename.split(".")[-1],
                    "is_key_frame": key, "height": 0, "width": 0, "filename": filename, "prev": "", "next": "",
                })  # fmt: skip
                if not key:
                    (root / filename).parent.mkdir(parents=True, exist_ok=True)
                    pts[:10].tofile(root / filename)
            if labelled:
                lfile = f"lidarseg/{version}/{sd}_lidarseg.bin"
                (root / lfile).parent.mkdir(parents=True, exist_ok=True)
                fine.tofile(root / lfile)
                lidarseg.append({"token": sd, "sample_data_token": sd, "filename": lfile})
        tables["scene"].append({"token": scene_token, "log_token": log_token, "nbr_samples": samples,
                                "first_sample_token": sample_tokens[0], "last_sample_token": sample_tokens[-1],
                                "name": scene_name, "description": "generated"})  # fmt: skip
    table_dir = root / version
    table_dir.mkdir(parents=True)
    for name, records in tables.items():
        (table_dir / f"{name}.json").write_text(json.dumps(records))
    if labelled:
        (table_dir / "lidarseg.json").write_text(json.dumps(lidarseg))
    return out


def copy_real_layout(dst: Path) -> Path:
    """The real sample's own folders (samples/, lidarseg/) copied to ``dst``."""
    shutil.copytree(NUSC_SAMPLE, dst)
    return dst


def devkit_unavailable(why: str) -> NoReturn:
    """The devkit referee cannot be built: fail in CI (``CI`` set to true/1/yes), else skip with the reason."""
    if os.environ.get("CI", "").strip().lower() in ("1", "true", "yes"):
        pytest.fail(f"nuscenes-devkit referee unavailable in CI: {why}")
    pytest.skip(f"nuscenes-devkit referee unavailable: {why}")
