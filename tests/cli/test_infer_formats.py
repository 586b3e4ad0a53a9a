"""``lidarseg infer`` on custom point clouds: every format round-trips, bad files stop the run, --sensor.

One real point cloud (2,000 points of the real SemanticKITTI scan, coordinates on a 1/1024 m grid and
intensities k/255, so every format stores it exactly) is written by the tests in every supported
format; each prediction must equal the one of the KITTI ``.bin``.
"""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from datasets2.pc_writers import write_las, write_pcd, write_ply
from test_train_eval_infer import SEQ, run_json

from lidarseg_cli.cli.app import main
from lidarseg_cli.datasets.semantickitti import INFO
from lidarseg_cli.engine.predictions import PREDICTIONS_MANIFEST, to_raw_labels


@pytest.fixture(scope="module")
def ckpt(minkunet_ckpt: Path) -> Path:
    """A MinkUNet-18-W16 checkpoint trained for 2 steps by ``lidarseg train`` (tests/conftest.py, shared)."""
    return minkunet_ckpt


@pytest.fixture(scope="module")
def cloud() -> np.ndarray:
    pts = np.fromfile(SEQ / "velodyne" / "000000.bin", dtype=np.float32).reshape(-1, 4)[::60][:2000].astype(np.float64)
    pts[:, :3] = np.round(pts[:, :3] * 1024) / 1024  # exact in float32 and in LAS with scale 1/1024
    pts[:, 3] = np.round(pts[:, 3] * 255) / 255  # 8-bit intensities: exact after every format's scaling
    return pts.astype(np.float32)


def write_all(folder: Path, pts: np.ndarray) -> dict[str, Path]:
    """The cloud in every format (name -> file); the KITTI .bin is the reference."""
    folder.mkdir(parents=True, exist_ok=True)
    files: dict[str, Path] = {}
    (folder / "kitti").mkdir()
    pts.tofile(files.setdefault("kitti", folder / "kitti" / "scan.bin"))
    for mode in ("ascii", "binary", "binary_compressed"):
        write_pcd(files.setdefault(f"pcd_{mode}", folder / f"pcd_{mode}.pcd"), pts, mode)
    for fmt in ("ascii", "binary_little_endian", "binary_big_endian"):
        write_ply(files.setdefault(f"ply_{fmt}", folder / f"ply_{fmt}.ply"), pts, fmt)  # uchar reflectance
    np.save(files.setdefault("npy", folder / "matrix.npy"), pts)
    rec = np.zeros(len(pts), dtype=[("X", "<f8"), ("Y", "<f8"), ("Z", "<f8"), ("Intensity", "<u1")])
    rec["X"], rec["Y"], rec["Z"], rec["Intensity"] = pts[:, 0], pts[:, 1], pts[:, 2], np.round(pts[:, 3] * 255)
    np.save(files.setdefault("npy_struct", folder / "struct.npy"), rec)
    np.savez(files.setdefault("npz", folder / "points.npz"), points=pts)
    np.savez(files.setdefault("npz_fields", folder / "fields.npz"), x=pts[:, 0], y=pts[:, 1], z=pts[:, 2],
             reflectance=pts[:, 3] * 65535)  # fmt: skip
    nus = np.concatenate([pts[:, :3], np.round(pts[:, 3:] * 255), np.zeros((len(pts), 1), np.float32)], axis=1)
    nus.astype(np.float32).tofile(files.setdefault("nuscenes", folder / "sweep.pcd.bin"))
    k16 = np.round(pts[:, 3] * 255).astype(np.uint16) * 257  # 16-bit intensities (÷ 65535 = k/255)
    if importlib.util.find_spec("laspy"):  # the optional extra (part of the test extras, with lazrs)
        write_las(files.setdefault("las", folder / "survey.las"), pts, scale=1 / 1024, intensity=k16)
    if importlib.util.find_spec("laspy") and importlib.util.find_spec("lazrs"):
        write_las(files.setdefault("laz", folder / "survey_c.laz"), pts, scale=1 / 1024, intensity=k16)
    return files


def _one_error(capsys: pytest.CaptureFixture[str], args: list[str], code: int) -> str:
    capsys.readouterr()
    assert main(args) == code
    err = capsys.readouterr().err.strip()
    assert err.startswith("lidarseg: error: ") and "\n" not in err and "Traceback" not in err, err
    return err


def _files(folder: Path) -> set[str]:
    return {str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file()}


def test_every_format_round_trips_through_infer(ckpt: Path, cloud: np.ndarray, tmp_path: Path) -> None:
    files = write_all(tmp_path / "in", cloud)
    before = _files(tmp_path / "in")
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "lidarseg_cli", "infer", "-c", str(ckpt), *map(str, files.values()), "-o", str(out)]
    proc = subprocess.run([*cmd, "--format", "npy", "--json", "--device", "cpu"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    res = json.loads(proc.stdout)
    assert res["scans"] == len(files) and res["points"] == len(files) * len(cloud)
    assert _files(tmp_path / "in") == before  # nothing written next to the inputs when --out is given
    reference = np.load(out / "scan.npy")
    assert reference.dtype == np.uint8 and reference.shape == (len(cloud),) and reference.max() < INFO.num_classes
    by_input = {o["input"]: o for o in res["outputs"]}
    for name, path in files.items():
        entry = by_input[str(path)]
        pred = np.load(entry["output"])
        np.testing.assert_array_equal(pred, reference, err_msg=name)
        if name != "kitti":
            assert Path(entry["output"]).name.endswith(".labels.npy") and entry["intensity_field"] is not None
    expected = {"pcd_binary": 1.0, "ply_ascii": 1 / 255, "npz_fields": 1 / 65535, "las": 1 / 65535, "nuscenes": 1 / 255}
    scales = {n: by_input[str(files[n])]["intensity_scale"] for n in expected if n in files}
    assert scales == pytest.approx({n: v for n, v in expected.items() if n in files})
    assert by_input[str(files["nuscenes"])]["output"] == str(out / "sweep.labels.npy")


def test_labels_next_to_the_inputs(ckpt: Path, cloud: np.ndarray, tmp_path: Path, capsys) -> None:
    folder = tmp_path / "mine"
    folder.mkdir()
    write_pcd(folder / "a.pcd", cloud, "binary")
    write_ply(folder / "b.ply", cloud, "binary_little_endian")
    res = run_json(capsys, ["infer", "-c", str(ckpt), str(folder / "a.pcd"), str(folder / "b.ply"), "--device", "cpu"])
    assert res["out"] is None and [o["output"] for o in res["outputs"]] == [str(folder / "a.label"),
                                                                           str(folder / "b.label")]  # fmt: skip
    raw = np.fromfile(folder / "a.label", dtype=np.uint32)
    assert raw.size == len(cloud) and set(np.unique(raw)) <= set(INFO.train_to_raw.tolist())  # official raw ids
    np.testing.assert_array_equal(np.fromfile(folder / "b.label", dtype=np.uint32), raw)
    run_json(capsys, ["infer", "-c", str(ckpt), str(folder / "a.pcd"), "--format", "npy", "--device", "cpu"])
    ids = np.load(folder / "a.labels.npy")
    np.testing.assert_array_equal(to_raw_labels(ids, tuple(INFO.train_to_raw.tolist())), raw)
    assert _files(folder) == {"a.pcd", "b.ply", "a.label", "b.label", "a.labels.npy", PREDICTIONS_MANIFEST}
    assert json.loads((folder / PREDICTIONS_MANIFEST).read_text()) == {"files": ["a.label", "a.labels.npy", "b.label"]}


def test_malformed_files_stop_the_run_before_anything_is_written(
    ckpt: Path, cloud: np.ndarray, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    folder = tmp_path / "bad"
    folder.mkdir()
    write_pcd(folder / "good.pcd", cloud, "binary")
    good = (folder / "good.pcd").read_bytes()
    (folder / "truncated.pcd").write_bytes(good[:-100])
    (folder / "noxyz.pcd").write_bytes(good.replace(b"FIELDS x y z", b"FIELDS a b c"))
    (folder / "nodata.pcd").write_bytes(good.split(b"DATA")[0])
    write_ply(folder / "p.ply", cloud, "binary_big_endian")
    (folder / "header.ply").write_bytes((folder / "p.ply").read_bytes().replace(b"property float y", b"property y"))
    (folder / "p.ply").unlink()
    (folder / "junk.npy").write_bytes(b"not numpy at all")
    nan = cloud.copy()
    nan[7, 2] = np.nan
    np.save(folder / "nan.npy", nan)
    np.savez(folder / "ab.npz", a=cloud[:, 0], b=cloud[:, 1])
    (folder / "junk.las").write_bytes(b"LASF" + b"\0" * 50)
    (folder / "empty.pcd").write_bytes(good.split(b"WIDTH")[0] + b"WIDTH 0\nHEIGHT 1\nPOINTS 0\nDATA ascii\n")
    cases = {
        "truncated.pcd": "is truncated",
        "noxyz.pcd": "has no x/y/z field (fields: a, b, c, intensity, rgb)",
        "nodata.pcd": "has no DATA line",
        "header.ply": "invalid header line",
        "junk.npy": "is not a valid .npy file",
        "nan.npy": "1 point(s) with NaN",
        "ab.npz": "has no x/y/z field (fields: a, b)",
        "junk.las": "is not a readable LAS/LAZ file",
        "empty.pcd": "has no points",
    }
    before = _files(folder)
    for name, message in cases.items():
        args = ["infer", "-c", str(ckpt), str(folder / "good.pcd"), str(folder / name), "--device", "cpu"]
        if name == "nan.npy":  # without --strict its NaN point is labelled 0 (test_missing_returns_...)
            args.append("--strict")
        err = _one_error(capsys, args, 4)
        assert message in err and name in err, err
        err = _one_error(capsys, [*args, "-o", str(tmp_path / "out"), "--format", "npy"], 4)
        assert message in err
    assert _files(folder) == before and not (tmp_path / "out").exists()  # not even good.pcd's labels


def test_usage_errors_and_refusals(ckpt: Path, cloud: np.ndarray, tmp_path: Path, capsys) -> None:
    folder = tmp_path / "u"
    folder.mkdir()
    write_pcd(folder / "a.pcd", cloud, "ascii")
    write_ply(folder / "a.ply", cloud, "ascii")
    np.save(folder / "c.npy", cloud)
    np.save(folder / "c.labels.npy", cloud)  # a point cloud whose name is c.npy's label file
    (folder / "x.xyz").write_text("1 2 3\n")
    c = ["infer", "-c", str(ckpt)]
    assert "would both write" in _one_error(capsys, [*c, str(folder / "a.pcd"), str(folder / "a.ply")], 2)
    err = _one_error(capsys, [*c, str(folder / "c.npy"), str(folder / "c.labels.npy"), "--format", "npy"], 2)
    assert "would overwrite the input" in err
    assert "not a supported scan or point-cloud file" in _one_error(capsys, [*c, str(folder / "x.xyz")], 2)
    # an output never replaces a file that is not an earlier prediction, e.g. ground truth beside the cloud
    truth = folder / "a.label"
    truth.write_bytes(b"ground truth")
    err = _one_error(capsys, [*c, str(folder / "a.pcd")], 2)
    assert "a.label exists and is not an earlier lidarseg prediction" in err and truth.read_bytes() == b"ground truth"
    # --out naming a file, or a path below one, is a usage error (it was a traceback)
    assert "is a file, not a folder" in _one_error(capsys, [*c, str(folder / "a.pcd"), "-o", str(truth)], 2)
    assert "lies below the file" in _one_error(capsys, [*c, str(folder / "a.pcd"), "-o", str(truth / "x")], 2)
    nus = tmp_path / "nuscenes"
    (nus / "v1.0-mini").mkdir(parents=True)
    (nus / "samples" / "LIDAR_TOP").mkdir(parents=True)
    scan = nus / "samples" / "LIDAR_TOP" / "s.pcd.bin"
    np.concatenate([cloud, np.zeros((len(cloud), 1), np.float32)], axis=1).tofile(scan)
    res = run_json(capsys, [*c, str(scan), "-o", str(nus / "preds"), "--device", "cpu"])  # a new folder: fine
    assert res["outputs"][0]["output"] == str(nus / "preds" / "s.label")
    res = run_json(capsys, [*c, str(scan), "-o", str(nus / "preds"), "--device", "cpu"])  # an earlier prediction
    assert res["outputs"][0]["output"] == str(nus / "preds" / "s.label")
    assert "only apply to --submission nuscenes" in _one_error(capsys, [*c, str(scan), "--eval-set", "val"], 2)
    assert "takes no input paths" in _one_error(capsys, [*c, str(scan), "--submission", "nuscenes"], 2)
    assert "needs --eval-set" in _one_error(capsys, [*c, "--submission", "nuscenes"], 2)
    err = _one_error(capsys, [*c, "--submission", "nuscenes", "--eval-set", "mini_val", "--root", str(nus)], 2)
    assert "needs a checkpoint trained on nuscenes" in err


def test_sensor_on_a_voxel_model_is_ignored_with_a_note(
    ckpt: Path, cloud: np.ndarray, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    np.save(tmp_path / "s.npy", cloud)
    plain = run_json(capsys, ["infer", "-c", str(ckpt), str(tmp_path / "s.npy"), "-o", str(tmp_path / "a")])
    capsys.readouterr()
    args = ["infer", "-c", str(ckpt), str(tmp_path / "s.npy"), "-o", str(tmp_path / "b"), "--sensor", "vlp16"]
    assert main([*args, "--json"]) == 0
    captured = capsys.readouterr()
    assert "--sensor vlp16 is ignored: minkunet is a voxel model" in " ".join(captured.err.split())
    assert json.loads(captured.out)["sensor"] == {"applied": False, "reason": "minkunet is a voxel model"}
    assert plain["sensor"] is None
    assert (tmp_path / "a" / "s.label").read_bytes() == (tmp_path / "b" / "s.label").read_bytes()
    err = _one_error(capsys, [*args[:-1], "beams=abc"], 3)
    assert "--sensor 'beams=abc': beams" in err
    assert "unknown key 'rows'" in _one_error(capsys, [*args[:-1], "rows=32"], 3)
    assert "is not a known sensor" in _one_error(capsys, [*args[:-1], "hdl-65"], 3)
    assert "must be above fov_down" in _one_error(capsys, [*args[:-1], "fov_up=-10,fov_down=10"], 3)


# ---- range-view models -----------------------------------------------------------------------------


RANGE = {  # small trained geometries: CENet's forward costs ~1 s per 16 x 512 image on one thread
    "frnet": {"height": 64, "width": 64, "fov_up": 3.0, "fov_down": -25.0},
    "cenet": {"height": 16, "width": 512, "fov_up": 10.0, "fov_down": -30.0, "knn": True},
}


def range_checkpoint(path: Path, family: str) -> Path:
    """A freshly initialised range-view checkpoint (SemanticKITTI classes) in the trainer's format."""
    from lidarseg_cli.backends.base import WEIGHT_LAYOUT
    from lidarseg_cli.config.schema import RunConfig
    from lidarseg_cli.engine.build import build_model, label_space
    from lidarseg_cli.engine.checkpoint import save_checkpoint
    from lidarseg_cli.plugins import PluginRegistry

    model_cfg = {"family": family, "variant": "resnet34", "options": RANGE[family]}
    config = RunConfig.model_validate({"model": model_cfg, "dataset": {"name": "semantickitti"}})
    registry = PluginRegistry()
    labels = label_space(config.dataset, registry=registry)
    torch.manual_seed(0)
    model = build_model(config, labels.num_classes, None, registry=registry)
    model.train()
    with torch.no_grad():  # a few batch-norm updates so eval-mode statistics are not the identity
        from lidarseg_cli.data.batch import collate

        pts = np.fromfile(SEQ / "velodyne" / "000001.bin", dtype=np.float32).reshape(-1, 4)[::40]
        model(collate([{"points": pts, "labels": None}]))
    save_checkpoint(
        {
            "model": {"family": family, "variant": "resnet34", "num_classes": labels.num_classes,
                      "class_names": list(labels.class_names), "state_dict": model.state_dict()},
            "backend": "native", "weight_layout": WEIGHT_LAYOUT, "dataset": labels.as_dict(),
            "config": config.model_dump(mode="json"), "state": {"step": 0},
        },
        path,
    )  # fmt: skip
    return path


def _logits(path: Path, points: np.ndarray, **geometry: float) -> torch.Tensor:
    """Logits of the checkpoint's weights in a model built with ``geometry`` (independent of the CLI)."""
    from lidarseg_cli.data.batch import collate
    from lidarseg_cli.engine.evaluation import forward_logits
    from lidarseg_cli.engine.restore import restore
    from lidarseg_cli.plugins import PluginRegistry

    restored = restore(path, overrides=[f"model.options.{k}={v}" for k, v in geometry.items()], backend=None,
                       device="cpu", registry=PluginRegistry())  # fmt: skip
    return forward_logits(restored.model, collate([{"points": points, "labels": None}]), restored.device)


@pytest.mark.parametrize("family", ["frnet", "cenet"])
def test_sensor_sets_the_range_image_of_range_view_models(
    family: str, cloud: np.ndarray, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = range_checkpoint(tmp_path / f"{family}.pt", family)
    np.save(tmp_path / "c.npy", cloud)
    base = ["infer", "-c", str(path), str(tmp_path / "c.npy"), "--format", "npy", "--device", "cpu"]
    trained_geometry = {"beams": RANGE[family]["height"], "fov_up": RANGE[family]["fov_up"],
                        "fov_down": RANGE[family]["fov_down"]}  # fmt: skip
    res = run_json(capsys, [*base, "-o", str(tmp_path / "vlp"), "--sensor", "vlp16"])
    assert res["sensor"] == {"applied": True, "beams": 16, "fov_up": 15.0, "fov_down": -15.0, "preset": "vlp16",
                             "trained": trained_geometry}  # fmt: skip
    vlp = _logits(path, cloud, height=16, fov_up=15.0, fov_down=-15.0)
    np.testing.assert_array_equal(np.load(tmp_path / "vlp" / "c.labels.npy"), vlp.argmax(1).numpy())
    run_json(capsys, [*base, "-o", str(tmp_path / "plain")])
    trained = _logits(path, cloud)
    np.testing.assert_array_equal(np.load(tmp_path / "plain" / "c.labels.npy"), trained.argmax(1).numpy())
    assert not torch.allclose(vlp, trained)  # the geometry really changed the network's input

    res = run_json(capsys, [*base, "-o", str(tmp_path / "b8"), "--sensor", "beams=8"])  # the rest: as trained
    assert res["sensor"] == {**res["sensor"], **trained_geometry, "beams": 8, "preset": None}
    assert np.load(tmp_path / "b8" / "c.labels.npy").shape == (len(cloud),)
    assert "multiple of 8 beams" in _one_error(capsys, [*base, "--sensor", "beams=12"], 3)
    low = trained_geometry["fov_down"]
    err = _one_error(capsys, [*base, "--sensor", f"fov_up={low - 5}"], 3)  # below the trained fov_down
    assert f"fov_up ({low - 5}) must be above fov_down ({low})" in err


def test_missing_returns_get_label_0_and_strict_refuses(ckpt: Path, cloud: np.ndarray, tmp_path: Path) -> None:
    """An organised driver cloud (``is_dense = False``): NaN / inf rows for missing returns."""
    pts = cloud.copy()
    missing = np.zeros(len(pts), dtype=bool)
    missing[::7] = True
    pts[missing, :3] = np.nan
    pts[3, 0] = np.inf
    missing[3] = True
    folder = tmp_path / "driver"
    folder.mkdir()
    write_pcd(folder / "organised.pcd", pts, "binary")
    write_pcd(folder / "dense.pcd", cloud, "binary")
    run = ["-m", "lidarseg_cli", "infer", "-c", str(ckpt), "--device", "cpu"]
    proc = subprocess.run([sys.executable, *run, str(folder / "organised.pcd"), str(folder / "dense.pcd"), "--json"],
                          capture_output=True, text=True)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    note = [line for line in proc.stderr.splitlines() if "NaN or infinite" in line]
    assert note == [f"{int(missing.sum())} point(s) with NaN or infinite coordinates in 1 of 2 scan(s) got label 0 "
                    "(unlabelled); --strict refuses such scans"]  # fmt: skip
    outputs = {Path(o["input"]).name: o for o in json.loads(proc.stdout)["outputs"]}
    assert outputs["organised.pcd"]["nonfinite_points"] == int(missing.sum())
    assert "nonfinite_points" not in outputs["dense.pcd"]
    raw = np.fromfile(folder / "organised.label", dtype=np.uint32)
    dense = np.fromfile(folder / "dense.label", dtype=np.uint32)
    assert raw.size == len(pts) and (raw[missing] == 0).all() and (raw[~missing] > 0).all()
    assert (dense > 0).all()
    strict = subprocess.run([sys.executable, *run, str(folder / "organised.pcd"), "--strict"], capture_output=True,
                            text=True)  # fmt: skip
    assert strict.returncode == 4 and "NaN or infinite coordinates" in strict.stderr
    assert len(strict.stderr.strip().splitlines()) == 1
