"""Custom point-cloud files: every format round-trips, malformed files give one-line DataErrors (exit 4)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from pc_writers import lzf_compress, write_las, write_pcd, write_ply

from lidarseg_cli.errors import DataError, ExitCode, UsageError
from lidarseg_cli.io import SENSOR_PRESETS, SensorConfig, labels_path, read_pointcloud, write_labels
from lidarseg_cli.io.pointclouds import lzf_decompress, normalize_intensity


@pytest.fixture
def cloud(kitti_root: Path) -> np.ndarray:
    """2,000 real points (x, y, z, remission in [0, 1]) of the real SemanticKITTI scan."""
    pts = np.fromfile(kitti_root / "sequences/00/velodyne/000000.bin", dtype=np.float32).reshape(-1, 4)
    return np.ascontiguousarray(pts[::60][:2000])


def _check(pc, pts: np.ndarray, intensity_tol: float = 1e-7) -> None:
    np.testing.assert_array_equal(pc.points[:, :3], pts[:, :3])
    np.testing.assert_allclose(pc.points[:, 3], pts[:, 3], atol=intensity_tol)
    assert pc.points.dtype == np.float32 and pc.points.shape == (len(pts), 4)


# ---- round trips ---------------------------------------------------------------------------------


@pytest.mark.parametrize("mode", ["ascii", "binary", "binary_compressed"])
def test_pcd_round_trip(tmp_path: Path, cloud: np.ndarray, mode: str) -> None:
    path = tmp_path / f"scan_{mode}.pcd"
    write_pcd(path, cloud, mode)
    pc = read_pointcloud(path)
    _check(pc, cloud)
    assert pc.format == "pcd" and pc.fields == ("x", "y", "z", "intensity", "rgb") and pc.intensity_scale == 1.0


def test_pcd_intensity_alias_and_8bit_scale(tmp_path: Path, cloud: np.ndarray) -> None:
    scaled = cloud.copy()
    scaled[:, 3] = np.round(cloud[:, 3] * 255)
    write_pcd(tmp_path / "a.pcd", scaled, "binary", intensity="i")
    pc = read_pointcloud(tmp_path / "a.pcd")
    assert pc.intensity_field == "i" and pc.intensity_scale == pytest.approx(1 / 255)
    np.testing.assert_allclose(pc.points[:, 3], scaled[:, 3] / 255, atol=1e-7)


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian", "binary_big_endian"])
def test_ply_round_trip(tmp_path: Path, cloud: np.ndarray, fmt: str) -> None:
    path = tmp_path / f"scan_{fmt}.ply"
    write_ply(path, cloud, fmt)
    pc = read_pointcloud(path)
    _check(pc, cloud, intensity_tol=0.5 / 255 + 1e-6)  # stored as uchar 0..255 -> divided by 255
    assert pc.intensity_field == "reflectance"


def test_numpy_round_trips(tmp_path: Path, cloud: np.ndarray) -> None:
    np.save(tmp_path / "m.npy", cloud.astype(np.float64))
    _check(read_pointcloud(tmp_path / "m.npy"), cloud)
    np.save(tmp_path / "xyz.npy", cloud[:, :3])
    pc = read_pointcloud(tmp_path / "xyz.npy")
    assert pc.intensity_field is None and not pc.points[:, 3].any()
    rec = np.zeros(len(cloud), dtype=[("X", "f4"), ("Y", "f4"), ("Z", "f4"), ("Remission", "f4")])
    rec["X"], rec["Y"], rec["Z"], rec["Remission"] = cloud.T
    np.save(tmp_path / "s.npy", rec)
    assert read_pointcloud(tmp_path / "s.npy").intensity_field == "Remission"
    _check(read_pointcloud(tmp_path / "s.npy"), cloud)
    np.savez(tmp_path / "p.npz", points=cloud)
    _check(read_pointcloud(tmp_path / "p.npz"), cloud)
    np.savez(tmp_path / "f.npz", x=cloud[:, 0], y=cloud[:, 1], z=cloud[:, 2], intensity=cloud[:, 3] * 65535)
    _check(read_pointcloud(tmp_path / "f.npz"), cloud, intensity_tol=1e-6)


def test_bin_formats(tmp_path: Path, cloud: np.ndarray, kitti_root: Path) -> None:
    real = kitti_root / "sequences/00/velodyne/000000.bin"
    pc = read_pointcloud(real)
    assert len(pc) == 124_668
    np.testing.assert_array_equal(pc.points, np.fromfile(real, dtype=np.float32).reshape(-1, 4))
    five = np.concatenate([cloud[:, :3], cloud[:, 3:] * 255, np.zeros((len(cloud), 1), np.float32)], axis=1)
    five.astype(np.float32).tofile(tmp_path / "n.pcd.bin")
    _check(read_pointcloud(tmp_path / "n.pcd.bin"), cloud, intensity_tol=1e-6)


def test_las_round_trip(tmp_path: Path, cloud: np.ndarray) -> None:
    pytest.importorskip("laspy")
    write_las(tmp_path / "a.las", cloud)
    pc = read_pointcloud(tmp_path / "a.las")
    np.testing.assert_allclose(pc.points[:, :3], cloud[:, :3], atol=1e-4)
    np.testing.assert_allclose(pc.points[:, 3], cloud[:, 3], atol=1e-4)


def test_las_without_laspy_is_a_clear_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "laspy", None)
    (tmp_path / "a.laz").write_bytes(b"LASF")
    with pytest.raises(DataError, match=r"needs the optional package laspy.*lidarseg\[las\]"):
        read_pointcloud(tmp_path / "a.laz")


def test_lzf_back_references_and_overlap() -> None:
    data = b"abcabcabcabcXYZ" * 50 + bytes(range(256)) * 3 + b"\x00" * 1000
    comp = lzf_compress(data)
    assert len(comp) < len(data) // 3  # literals alone only add bytes: back-references were used
    assert lzf_decompress(comp, len(data)) == data
    with pytest.raises(DataError, match="before the start"):
        lzf_decompress(bytes([0x20, 0x05]), 3)


def test_intensity_rule() -> None:
    assert normalize_intensity(np.array([0.0, 0.5, 1.0]))[1] == 1.0
    assert normalize_intensity(np.array([0, 17, 255]))[1] == pytest.approx(1 / 255)
    v, s = normalize_intensity(np.array([0, 300, 65535]))
    assert s == pytest.approx(1 / 65535) and v.max() == 1.0
    assert normalize_intensity(np.array([-2.0, 0.5]))[0].min() == 0.0


def test_write_labels(tmp_path: Path, cloud: np.ndarray) -> None:
    src = tmp_path / "scan.pcd"
    write_pcd(src, cloud, "binary")
    labels = np.arange(len(cloud)) % 20
    out = write_labels(src, labels, num_points=len(read_pointcloud(src)))
    assert out == tmp_path / "scan.labels.npy" and out == labels_path(src)
    back = np.load(out)
    assert back.dtype == np.uint8 and np.array_equal(back, labels)
    kitti = write_labels(tmp_path / "x.pcd.bin", labels * 10, "label")
    assert kitti.name == "x.label" and np.array_equal(np.fromfile(kitti, np.uint32), labels * 10)
    with pytest.raises(UsageError, match="labels for 3 points"):
        write_labels(src, np.arange(5), num_points=3)
    with pytest.raises(UsageError, match=r"0\.\.255"):
        write_labels(src, np.array([256]))


# ---- malformed files ---------------------------------------------------------------------------


def _one_line(exc: pytest.ExceptionInfo[DataError]) -> str:
    text = str(exc.value)
    assert "\n" not in text and exc.value.exit_code == ExitCode.DATA == 4
    return text


def test_malformed_files(tmp_path: Path, cloud: np.ndarray) -> None:
    write_pcd(tmp_path / "t.pcd", cloud, "binary")
    data = (tmp_path / "t.pcd").read_bytes()
    (tmp_path / "trunc.pcd").write_bytes(data[:-100])
    with pytest.raises(DataError, match="is truncated") as exc:
        read_pointcloud(tmp_path / "trunc.pcd")
    assert "trunc.pcd" in _one_line(exc)
    (tmp_path / "nofields.pcd").write_bytes(data.replace(b"FIELDS x y z intensity rgb\n", b""))
    with pytest.raises(DataError, match="no FIELDS line") as exc:
        read_pointcloud(tmp_path / "nofields.pcd")
    _one_line(exc)
    (tmp_path / "badsize.pcd").write_bytes(data.replace(b"SIZE 4 4 4 4 4", b"SIZE 4 4 4 3 4"))
    with pytest.raises(DataError, match="invalid SIZE/TYPE"):
        read_pointcloud(tmp_path / "badsize.pcd")
    (tmp_path / "nodata.pcd").write_bytes(data.split(b"DATA")[0])
    with pytest.raises(DataError, match="no DATA line"):
        read_pointcloud(tmp_path / "nodata.pcd")
    (tmp_path / "noxyz.pcd").write_bytes(data.replace(b"FIELDS x y z", b"FIELDS a b c"))
    with pytest.raises(DataError, match=r"has no x/y/z field \(fields: a, b, c, intensity, rgb\)") as exc:
        read_pointcloud(tmp_path / "noxyz.pcd")
    _one_line(exc)
    write_pcd(tmp_path / "c.pcd", cloud, "binary_compressed")
    comp = (tmp_path / "c.pcd").read_bytes()
    (tmp_path / "ctrunc.pcd").write_bytes(comp[:-50])
    with pytest.raises(DataError, match="truncated"):
        read_pointcloud(tmp_path / "ctrunc.pcd")
    write_pcd(tmp_path / "a.pcd", cloud[:5], "ascii")
    ascii_data = (tmp_path / "a.pcd").read_bytes()
    (tmp_path / "atrunc.pcd").write_bytes(ascii_data[: ascii_data.rindex(b"\n", 0, -1)])
    with pytest.raises(DataError, match="is truncated"):
        read_pointcloud(tmp_path / "atrunc.pcd")

    write_ply(tmp_path / "p.ply", cloud, "binary_little_endian")
    ply = (tmp_path / "p.ply").read_bytes()
    (tmp_path / "ptrunc.ply").write_bytes(ply[: len(ply) // 2])
    with pytest.raises(DataError, match="is truncated"):
        read_pointcloud(tmp_path / "ptrunc.ply")
    (tmp_path / "magic.ply").write_bytes(b"plx" + ply[3:])
    with pytest.raises(DataError, match="not a PLY file"):
        read_pointcloud(tmp_path / "magic.ply")
    (tmp_path / "type.ply").write_bytes(ply.replace(b"property float y", b"property float7 y"))
    with pytest.raises(DataError, match="invalid header line 'property float7 y'") as exc:
        read_pointcloud(tmp_path / "type.ply")
    _one_line(exc)

    (tmp_path / "odd.bin").write_bytes(b"\x00" * 18)
    with pytest.raises(DataError, match="not a non-zero multiple of 16"):
        read_pointcloud(tmp_path / "odd.bin")
    np.save(tmp_path / "flat.npy", np.zeros(7))
    with pytest.raises(DataError, match=r"shape \(7,\)"):
        read_pointcloud(tmp_path / "flat.npy")
    (tmp_path / "junk.npy").write_bytes(b"not numpy")
    with pytest.raises(DataError, match=r"not a valid \.npy"):
        read_pointcloud(tmp_path / "junk.npy")
    nan = cloud.copy()
    nan[3, 0] = np.nan
    np.save(tmp_path / "nan.npy", nan)
    with pytest.raises(DataError, match="1 point"):
        read_pointcloud(tmp_path / "nan.npy")
    with pytest.raises(DataError, match="does not exist"):
        read_pointcloud(tmp_path / "missing.ply")
    with pytest.raises(UsageError, match="unsupported point-cloud file"):
        read_pointcloud(tmp_path / "x.xyz")


def test_sensor_config() -> None:
    assert SENSOR_PRESETS["hdl64"] == SensorConfig()
    assert SENSOR_PRESETS["hdl32"].beams == 32
    with pytest.raises(ValueError, match="fov_up"):
        SensorConfig(beams=32, fov_up=-30, fov_down=10)
