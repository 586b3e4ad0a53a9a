"""Shared test helpers: paths to the real test data in ``tests/data``, a subprocess runner for the
CLI, fake plugin distributions, and the parity checks of sparse-backend adapters against native."""

from __future__ import annotations

import copy
import math
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import torch

REPO_ROOT = Path(__file__).resolve().parents[1]
TEST_DATA = REPO_ROOT / "tests" / "data"
"""The real samples kept in the repository (see ``tests/data/README.md`` for their licences)."""
SEMANTICKITTI_ROOT = TEST_DATA / "semantickitti"
"""SemanticKITTI root holding sequence 00, scans 000000-000002 with their labels."""
KITTI_SEQ = SEMANTICKITTI_ROOT / "sequences" / "00"
NUSCENES_SAMPLE = TEST_DATA / "nuscenes-sample"
"""One nuScenes LIDAR_TOP scan (40 points) and its lidarseg labels."""


def require_test_data(path: Path) -> Path:
    """``path`` if it exists; otherwise the test fails (never skips) and names what is missing.

    The samples are part of the repository, so their absence is a broken checkout, not an
    optional dependency.
    """
    import pytest

    if not path.exists():
        pytest.fail(f"test data {path} is missing: it belongs to the repository (tests/data); restore it with git")
    return path


def kitti_scan(index: int) -> Path:
    """``velodyne/NNNNNN.bin`` of the real SemanticKITTI sample (fails the test when missing)."""
    return require_test_data(KITTI_SEQ / "velodyne" / f"{index:06d}.bin")


def run_cli(
    *args: str,
    env: dict[str, str] | None = None,
    cwd: Path | None = None,
    timeout: float = 300,
    python_flags: tuple[str, ...] = (),
) -> subprocess.CompletedProcess[str]:
    """Run ``python -m lidarseg_cli ARGS`` in a fresh interpreter, as a user would."""
    full_env = {**os.environ, **(env or {})}
    return subprocess.run(
        [sys.executable, *python_flags, "-m", "lidarseg_cli", *args],
        capture_output=True,
        text=True,
        env=full_env,
        cwd=cwd,
        timeout=timeout,
    )


def kitti_train_sets(iterations: int) -> list[str]:
    """``--set`` values for a short run on the real SemanticKITTI sample: sequence 00 for training and
    validation, 0.4 m voxels, no cache, ``iterations`` steps of batch 1, one validation at the end, seed 1."""
    return [
        f'dataset.root="{SEMANTICKITTI_ROOT}"',
        'dataset.splits={train = ["00"], val = ["00"]}',
        "dataset.voxel_size=0.4",
        "dataset.cache=false",
        f"train.iterations={iterations}",
        "train.batch_size=1",
        f"train.val_interval={iterations}",
        "train.seed=1",
    ]


def train_on_kitti(work: Path, *sets: str, iterations: int = 2) -> Path:
    """``lidarseg train -p minkunet-18-w16`` (a fresh interpreter) for ``iterations`` steps of batch 1 on the
    real SemanticKITTI sample (0.4 m voxels, seed 1) into ``work``; returns its ``last.pt``.

    ``sets``: more ``--set`` overrides, after the defaults (e.g. another model family).
    """
    base = kitti_train_sets(iterations)
    args = ["train", "-p", "minkunet-18-w16", *[a for s in (*base, *sets) for a in ("--set", s)], "-w", str(work)]
    proc = run_cli(*args, "--device", "cpu", cwd=work)
    assert proc.returncode == 0, proc.stderr
    return work / "last.pt"


def make_fake_distribution(site: Path, name: str, version: str, entry_points: dict[str, dict[str, str]]) -> Path:
    """Write a minimal ``*.dist-info`` with entry points into ``site`` (a directory on sys.path).

    This is exactly what pip leaves behind for an installed distribution, so discovery sees it as
    a real third-party plugin.
    """
    site.mkdir(parents=True, exist_ok=True)
    info = site / f"{name.replace('-', '_')}-{version}.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: {version}\n")
    lines = []
    for group, eps in entry_points.items():
        lines.append(f"[{group}]")
        lines += [f"{k} = {v}" for k, v in eps.items()]
        lines.append("")
    (info / "entry_points.txt").write_text("\n".join(lines))
    return info


# --------------------------------------------------------------------------------------------------
# Parity of a sparse backend (an adapter plugin) with the native reference, used by tests/adapters.


def conv_spec(k, s=(1, 1, 1), p=(0, 0, 0), transposed=False) -> dict[str, Any]:
    """Keyword arguments of one ``conv3d`` call."""
    return {"kernel_size": k, "stride": s, "padding": p, "transposed": transposed}


OP_CASES: dict[str, list[dict[str, Any]]] = {
    "subm_k3": [conv_spec((3, 3, 3))],
    "subm_anisotropic_133": [conv_spec((1, 3, 3))],
    "subm_anisotropic_313": [conv_spec((3, 1, 3))],
    "subm_1x1": [conv_spec((1, 1, 1))],
    "down_k2s2": [conv_spec((2, 2, 2), (2, 2, 2))],
    "down_k2s2_then_inverse": [conv_spec((2, 2, 2), (2, 2, 2)), conv_spec((2, 2, 2), (2, 2, 2), transposed=True)],
    "down_k3s2p1": [conv_spec((3, 3, 3), (2, 2, 2), (1, 1, 1))],
    "down_k3s2p1_then_inverse": [
        conv_spec((3, 3, 3), (2, 2, 2), (1, 1, 1)),
        conv_spec((3, 3, 3), (2, 2, 2), (1, 1, 1), transposed=True),
    ],
    "down_anisotropic_k3_s221_p1": [conv_spec((3, 3, 3), (2, 2, 1), (1, 1, 1))],
}
"""Conv chains checked op by op: submanifold, strided, strided followed by its transposed conv."""


def rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    """Max abs error of ``a`` against the reference ``b``, relative to ``b``'s max abs value."""
    return float((a - b).abs().max() / b.abs().max().clamp_min(1e-12))


def run_ops(be, coords, feats, weights, ops):
    """Apply ``ops`` (conv kwargs), return coords/feats sorted by key and grads for a fixed upstream."""
    from lidarseg_cli.backends.points import pack_keys

    f = feats.clone().requires_grad_()
    w = [t.clone().requires_grad_() for t in weights]
    x = be.sparse_tensor(coords, f)
    for spec, wt in zip(ops, w, strict=True):
        x = be.conv3d(x, wt, None, **spec)
    order = torch.argsort(pack_keys(x.coords))
    g = torch.randn(x.feats.shape, generator=torch.Generator().manual_seed(0), dtype=x.feats.dtype)
    upstream = torch.empty_like(g)
    upstream[order] = g  # the same upstream gradient per output coordinate on both backends
    (x.feats * upstream).sum().backward()
    return x.coords[order], x.feats[order].detach(), f.grad, [t.grad for t in w]


def assert_op_parity(backend, points: torch.Tensor, ops, *, voxel_size: float = 0.2, tol: float = 1e-5):
    """``ops`` on ``backend`` and on native from the same real scan, weights and upstream gradient.

    Asserts identical output coordinates and forward, input-feature and weight gradients within
    relative ``tol`` (max abs error over max abs value); returns the measured errors.
    """
    from lidarseg_cli.backends.native import NativeBackend
    from lidarseg_cli.backends.points import voxelize

    coords = voxelize(points, voxel_size).coords
    g = torch.Generator().manual_seed(1)
    channels = [16, 24, 8]
    feats = torch.randn(coords.shape[0], channels[0], generator=g)
    weights = [
        torch.randn(math.prod(spec["kernel_size"]), channels[i], channels[i + 1], generator=g) * 0.2
        for i, spec in enumerate(ops)
    ]
    threads = torch.get_num_threads()
    nc, nf, ndx, ndw = run_ops(NativeBackend(), coords, feats, weights, ops)
    bc, bf, bdx, bdw = run_ops(backend, coords, feats, weights, ops)
    assert torch.get_num_threads() == threads, "the backend must leave torch's thread count as it was"
    assert nc.shape == bc.shape and torch.equal(nc, bc), "output coordinates differ"
    errors = {"forward": rel_err(bf, nf), "grad_input": rel_err(bdx, ndx)}
    errors.update({f"grad_weight{i}": rel_err(a, b) for i, (a, b) in enumerate(zip(bdw, ndw, strict=True))})
    assert all(e <= tol for e in errors.values()), errors
    return errors


def assert_minkunet_parity(points: torch.Tensor, backend) -> dict[str, float]:
    """A whole MinkUNet-34-W32 (0.4 m voxels) forward + loss + backward on ``backend`` and on native.

    The same weights, batch and labels on both. Logits must agree within relative 1e-4. For the
    gradients "within float32 rounding" is measured, not assumed: native's float32 parameter and
    input-point gradients' own relative L2 error against a float64 native run sets the scale, and
    ``backend`` must stay on that scale (at most 4 times native's). Returns the measured errors.
    """
    from lidarseg_cli.backends.native import NativeBackend
    from lidarseg_cli.data.batch import collate
    from lidarseg_cli.models import create_model

    torch.manual_seed(0)
    labels = torch.randint(0, 19, (points.shape[0],)).numpy()
    model = create_model("minkunet", "34-w32", num_classes=19, voxel_size=0.4)

    def run(model, be, dtype):
        batch = collate([{"points": points.numpy().astype(dtype), "labels": labels}])
        batch.points = batch.points.to(getattr(torch, dtype)).requires_grad_()
        model.zero_grad(set_to_none=True)
        logits = model.forward(batch, backend=be)
        model.loss(logits, batch.labels).backward()
        grads = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
        return logits.detach(), grads, batch.points.grad

    ln, gn, pn = run(model, NativeBackend(), "float32")
    lb, gb, pb = run(model, backend, "float32")
    assert gn.keys() == gb.keys() and len(gn) > 100
    _, g64, p64 = run(copy.deepcopy(model).double(), NativeBackend(), "float64")

    def flat(grads):
        return torch.cat([grads[k].flatten() for k in gn]).double()

    def l2(a, b):
        return float((a.double() - b).norm() / b.norm())

    errors = {
        "logits": rel_err(lb, ln),
        "logits_abs": float((lb - ln).abs().max()),
        "grad_params_native_vs_f64": l2(flat(gn), flat(g64)),
        "grad_params_vs_f64": l2(flat(gb), flat(g64)),
        "grad_points_native_vs_f64": l2(pn, p64),
        "grad_points_vs_f64": l2(pb, p64),
    }
    assert errors["logits"] <= 1e-4, errors
    for what in ("params", "points"):
        native_err, backend_err = errors[f"grad_{what}_native_vs_f64"], errors[f"grad_{what}_vs_f64"]
        assert native_err < 1e-2, errors
        assert backend_err <= 4 * native_err + 1e-6, (
            f"{backend.name} {what} gradients are {backend_err:.2e} from float64, native float32 only {native_err:.2e}"
        )
    return errors
