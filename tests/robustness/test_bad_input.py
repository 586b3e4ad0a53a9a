"""The bad-input matrix (docs/robustness.md): every case through the CLI, its exit code and one-line message."""

from __future__ import annotations

import hashlib
import io
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import SEMANTICKITTI_ROOT, require_test_data

from lidarseg_cli.cli.app import main
from lidarseg_cli.config.schema import DatasetConfig, RunConfig
from lidarseg_cli.engine import checkpoint as ckpt
from lidarseg_cli.engine.build import label_space
from lidarseg_cli.plugins import PluginRegistry

REPO = Path(__file__).resolve().parents[2]
KITTI = SEMANTICKITTI_ROOT


def run_cli(capsys: pytest.CaptureFixture[str], args: list[str]) -> tuple[int, str]:
    capsys.readouterr()
    code = main(args)
    err = capsys.readouterr().err
    return code, err


def one_error_line(err: str) -> str:
    lines = [line for line in err.strip().splitlines() if line.startswith("lidarseg: error: ")]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def snapshot(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in root.rglob("*") if p.is_file()
    }


@pytest.fixture
def one_scan(tmp_path: Path) -> Path:
    """A writable data set root with one real scan (sequence 00, scan 000000)."""
    require_test_data(KITTI / "sequences" / "00")
    seq = tmp_path / "kitti" / "sequences" / "00"
    for sub, suffix in (("velodyne", ".bin"), ("labels", ".label")):
        (seq / sub).mkdir(parents=True)
        shutil.copy(KITTI / "sequences" / "00" / sub / f"000000{suffix}", seq / sub / f"000000{suffix}")
    return tmp_path / "kitti"


def train_args(root: Path, work: Path, *extra: str) -> list[str]:
    sets = [
        f'dataset.root="{root}"',
        'dataset.splits={train = ["00"], val = ["00"]}',
        "dataset.voxel_size=0.8",
        "dataset.cache=false",
        "train.iterations=1",
        "train.batch_size=1",
    ]
    return [
        "train",
        "-p",
        "minkunet-18-w16",
        *[a for s in sets for a in ("--set", s)],
        "-w",
        str(work),
        "--device",
        "cpu",
        *extra,
    ]


# -- scans and labels ------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("case", "match"),
    [
        ("bin16", "not a multiple of 16"),
        ("empty", "is empty (0 points)"),
        ("nan", "NaN or infinite"),
        ("label_count", "labels but scan"),
        ("label_missing", "is missing for scan"),
    ],
)
def test_malformed_scans_and_labels(
    one_scan: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], case: str, match: str
) -> None:
    seq = one_scan / "sequences" / "00"
    scan, label = seq / "velodyne" / "000000.bin", seq / "labels" / "000000.label"
    if case == "bin16":
        scan.write_bytes(scan.read_bytes() + b"\0" * 4)
    elif case == "empty":
        scan.write_bytes(b"")
    elif case == "nan":
        pts = np.fromfile(scan, dtype=np.float32).reshape(-1, 4)
        pts[7, 2] = np.inf
        pts.tofile(scan)
    elif case == "label_count":
        label.write_bytes(label.read_bytes()[:-4])
    else:
        label.unlink()
    before = snapshot(one_scan)
    code, err = run_cli(capsys, train_args(one_scan, tmp_path / "work"))
    assert code == 4 and match in one_error_line(err)
    assert snapshot(one_scan) == before
    assert not list((tmp_path / "work").glob("*.pt"))  # no checkpoint of a run that never trained


# -- presets and overrides -------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("preset", "sets", "match"),
    [
        ("[train]\nlearning_rate = 0.1\n", [], "train.learning_rate: unknown key"),
        ("[train]\nlr = 0.1\n", ["train.lr=fast"], "train.lr: Input should be a valid number"),
        ("[train]\nbatch_size = 2\n", ["train.batch_size=0"], "train.batch_size: Input should be greater"),
        ("[model]\nfamily = 'nosuchnet'\n", [], "installed: "),
        ("[backend]\nname = 'nosuchbackend'\n", [], "no backend named 'nosuchbackend' is installed (installed: "),
        ("[[augmentations]]\nname = 'nosuchaug'\n", [], "no augmentation named 'nosuchaug'"),
        ("[train\nlr = 1\n", [], "is not valid TOML"),
    ],
    ids=["unknown-key", "wrong-type", "out-of-range", "unknown-model", "unknown-backend", "unknown-aug", "syntax"],
)
def test_bad_presets(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], preset: str, sets: list[str], match: str
) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(preset)
    code, err = run_cli(
        capsys, ["train", "-p", str(path), *[a for s in sets for a in ("--set", s)], "-w", str(tmp_path / "w")]
    )
    assert code == 3 and match in one_error_line(err)
    assert not (tmp_path / "w").exists()


def test_preset_path_that_is_a_directory(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "dir.toml").mkdir()
    code, err = run_cli(capsys, ["train", "-p", str(tmp_path / "dir.toml")])
    assert code == 3 and "is a directory, not a TOML file" in one_error_line(err)


# -- checkpoints -----------------------------------------------------------------------------------
def _payload(num_classes: int = 19, variant: str = "18-w16") -> dict:
    labels = label_space(DatasetConfig(name="semantickitti"), registry=PluginRegistry())
    config = RunConfig.model_validate(
        {
            "model": {"family": "minkunet", "variant": variant},
            "dataset": {"name": "semantickitti", "root": "/nonexistent"},
        }
    )
    return {
        "model": {
            "family": "minkunet",
            "variant": variant,
            "num_classes": num_classes,
            "class_names": list(labels.class_names)[:num_classes],
            "state_dict": {},
        },
        "backend": "native",
        "dataset": labels.as_dict(),
        "config": config.model_dump(mode="json"),
        "state": {"step": 1},
    }


class Evil:
    def __reduce__(self) -> tuple:
        return (os.system, ("touch /tmp/lidarseg-pwned",))


@pytest.mark.parametrize(
    ("case", "sets", "match"),
    [
        ("other-model", ["model.variant=18-w32"], "holds a minkunet/18-w16 model, not minkunet/18-w32"),
        ("class-count", [], "was trained for 5 classes, this run has 19"),
        ("not-a-checkpoint", [], "is not a lidarseg checkpoint"),
        ("truncated", [], "is not a lidarseg checkpoint"),
        ("torn", [], "is truncated or torn"),
        ("corrupt", [], "corrupt (checksum mismatch)"),
        ("pickled-code", [], "refusing to load it"),
        ("directory", [], "is a directory, not a file"),
        ("missing", [], "does not exist"),
    ],
)
def test_bad_checkpoints(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], case: str, sets: list[str], match: str
) -> None:
    path = tmp_path / "model.pt"
    if case in ("other-model", "truncated", "torn", "corrupt"):
        ckpt.save_checkpoint(_payload(), path)
    elif case == "class-count":
        ckpt.save_checkpoint(_payload(num_classes=5), path)
    elif case == "not-a-checkpoint":
        path.write_bytes(np.arange(100, dtype=np.float32).tobytes())
    elif case == "pickled-code":
        buf = io.BytesIO()
        torch.save({"format": ckpt.FORMAT, "evil": Evil()}, buf)
        data = buf.getvalue()
        path.write_bytes(data + ckpt.TRAILER.pack(ckpt.MAGIC, len(data), hashlib.sha256(data).digest()))
    elif case == "directory":
        path.mkdir()
    data = path.read_bytes() if path.is_file() else b""
    if case == "truncated":
        path.write_bytes(data[: len(data) // 2])
    elif case == "torn":  # a trailer from a complete write, but half of the payload
        path.write_bytes(data[: len(data) // 2] + data[-ckpt.TRAILER.size :])
    elif case == "corrupt":
        path.write_bytes(data[:100] + bytes([data[100] ^ 1]) + data[101:])
    code, err = run_cli(
        capsys, ["eval", "--checkpoint", str(path), *[a for s in sets for a in ("--set", s)], "--device", "cpu"]
    )
    assert code == 4 and match in one_error_line(err)
    assert not Path("/tmp/lidarseg-pwned").exists()


# -- work and output directories -------------------------------------------------------------------
def test_out_that_would_replace_ground_truth_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "m.pt"
    ckpt.save_checkpoint(_payload(), path)
    scans = tmp_path / "scans"
    scans.mkdir()
    shutil.copy(KITTI / "sequences" / "00" / "velodyne" / "000000.bin", scans / "000000.bin")
    shutil.copy(KITTI / "sequences" / "00" / "labels" / "000000.label", scans / "000000.label")  # ground truth
    before = snapshot(scans)
    code, err = run_cli(capsys, ["infer", "--checkpoint", str(path), str(scans / "000000.bin"), "--out", str(scans)])
    assert code == 2 and "is not an earlier lidarseg prediction; refusing to replace it" in one_error_line(err)
    assert snapshot(scans) == before


def test_work_dir_inside_the_dataset_root_or_a_file_is_refused(
    one_scan: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    before = snapshot(one_scan)
    code, err = run_cli(capsys, train_args(one_scan, one_scan / "runs"))
    assert code == 2 and "refusing to write into your data" in one_error_line(err)
    (tmp_path / "file").write_text("x")
    code, err = run_cli(capsys, train_args(one_scan, tmp_path / "file"))
    assert code == 2 and "is a file, not a directory" in one_error_line(err)
    assert snapshot(one_scan) == before


_CHILD = """
import resource, signal, sys
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
limit = int(sys.argv[1])
if limit:
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
from lidarseg_cli.cli.app import main
sys.exit(main(sys.argv[2:]))
"""


def _child(args: list[str], *, fsize: int = 0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", _CHILD, str(fsize), *args], capture_output=True, text=True, timeout=300
    )


def test_read_only_work_dir(
    one_scan: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    work = tmp_path / "ro"
    work.mkdir()
    work.chmod(0o555)
    if os.geteuid() == 0:  # root ignores file modes: make creating files in the directory fail as it would
        import tempfile

        from lidarseg_cli.cli import train as train_cli

        def refuse(*args: object, dir: object = None, **kwargs: object) -> object:
            if dir is not None and Path(str(dir)) == work:
                raise PermissionError(13, "Permission denied", str(work))
            return tempfile.TemporaryFile(*args, dir=dir, **kwargs)  # type: ignore[call-overload]

        monkeypatch.setattr(train_cli.tempfile, "TemporaryFile", refuse)
    code, err = run_cli(capsys, train_args(one_scan, work))
    assert code == 4 and "is not writable: Permission denied" in one_error_line(err)
    assert not list(work.iterdir())


def test_full_disk_while_checkpointing_keeps_the_previous_checkpoint(one_scan: Path, tmp_path: Path) -> None:
    work = tmp_path / "full"
    ckpt.save_checkpoint(_payload(), work / "last.pt")  # a previous run's checkpoint
    before = (work / "last.pt").read_bytes()
    args = [*train_args(one_scan, work), "--set", "train.checkpoint_interval=1", "--set", "train.val_interval=5"]
    proc = _child(args, fsize=1 << 20)  # files may grow to 1 MiB: the logs fit, a MinkUNet checkpoint does not
    assert proc.returncode == 4, proc.stderr[-2000:]
    assert "cannot write checkpoint" in one_error_line(proc.stderr) and "File too large" in proc.stderr
    assert (work / "last.pt").read_bytes() == before  # atomic: the old checkpoint is intact
    assert not [p for p in work.iterdir() if ".tmp" in p.name]  # no temporary file (.NAME.tmpPID) left
