"""Losses against hand-computed values and brute-force evaluations of their definitions."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from lidarseg_cli.models.losses import boundary_loss, cross_entropy, lovasz_grad, lovasz_softmax


def _jaccard_set_loss(mistakes: set[int], fg: set[int]) -> float:
    """Δ_J(M) = |M| / |fg ∪ M|: the Jaccard loss when the points in ``M`` are mispredicted."""
    union = fg | mistakes
    return len(mistakes) / len(union) if union else 0.0


def _lovasz_extension_integral(errors: list[float], fg: set[int]) -> float:
    """The Lovász extension as ∫₀¹ Δ({i : m_i ≥ t}) dt (an independent definition, m ∈ [0, 1])."""
    cuts = sorted({0.0, *errors, 1.0})
    total = 0.0
    for lo, hi in itertools.pairwise(cuts):
        t = 0.5 * (lo + hi)
        total += (hi - lo) * _jaccard_set_loss({i for i, m in enumerate(errors) if m >= t}, fg)
    return total


def _lovasz_brute(probs: np.ndarray, labels: np.ndarray, classes: list[int]) -> float:
    per_class = []
    for c in classes:
        fg = {i for i, y in enumerate(labels) if y == c}
        errors = [abs(float(y == c) - float(p)) for y, p in zip(labels, probs[:, c], strict=True)]
        per_class.append(_lovasz_extension_integral(errors, fg))
    return float(np.mean(per_class))


def test_lovasz_hand_computed_three_points() -> None:
    probs = torch.tensor([[0.9, 0.1], [0.4, 0.6], [0.3, 0.7]], dtype=torch.float64)
    labels = torch.tensor([0, 0, 1])
    # class 0: errors (0.1, 0.6, 0.3) → 0.6·½ + 0.3·(⅔ − ½) + 0.1·(1 − ⅔) = 0.38333…
    # class 1: errors (0.1, 0.6, 0.3) → 0.6·½ + 0.3·(1 − ½) + 0.1·0 = 0.45
    expected = (0.6 / 2 + 0.3 / 6 + 0.1 / 3 + 0.45) / 2
    assert lovasz_softmax(probs, labels).item() == pytest.approx(expected, abs=1e-12)


def test_lovasz_grad_is_jaccard_difference() -> None:
    gt = torch.tensor([1.0, 0.0, 1.0, 0.0, 0.0], dtype=torch.float64)
    fg = {0, 2}
    expected = [_jaccard_set_loss(set(range(k + 1)), fg) - _jaccard_set_loss(set(range(k)), fg) for k in range(5)]
    assert lovasz_grad(gt).tolist() == pytest.approx(expected, abs=1e-12)


@pytest.mark.parametrize("seed", range(6))
def test_lovasz_matches_integral_definition(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n, c = int(rng.integers(3, 6)), int(rng.integers(2, 4))
    probs = torch.softmax(torch.from_numpy(rng.normal(size=(n, c))), dim=1)
    labels = torch.from_numpy(rng.integers(0, c, size=n))
    present = sorted(set(labels.tolist()))
    got = lovasz_softmax(probs, labels).item()
    assert got == pytest.approx(_lovasz_brute(probs.numpy(), labels.numpy(), present), abs=1e-9)
    got_all = lovasz_softmax(probs, labels, classes="all").item()
    assert got_all == pytest.approx(_lovasz_brute(probs.numpy(), labels.numpy(), list(range(c))), abs=1e-9)


def test_lovasz_ignore_and_gradient() -> None:
    torch.manual_seed(0)
    logits = torch.randn(6, 3, dtype=torch.float64, requires_grad=True)
    labels = torch.tensor([0, 1, 255, 2, 255, 1])
    loss = lovasz_softmax(torch.softmax(logits, 1), labels)
    keep = labels != 255
    ref = lovasz_softmax(torch.softmax(logits[keep], 1), labels[keep])
    assert loss.item() == pytest.approx(ref.item(), abs=1e-12)
    loss.backward()
    assert torch.isfinite(logits.grad).all()
    assert torch.all(logits.grad[~keep] == 0) and logits.grad[keep].abs().sum() > 0
    # perfect predictions give zero loss; all-ignored gives 0 with a gradient path
    onehot = torch.eye(3, dtype=torch.float64)[torch.tensor([0, 1, 2])]
    assert lovasz_softmax(onehot, torch.tensor([0, 1, 2])).item() == 0.0
    empty = lovasz_softmax(torch.softmax(logits, 1), torch.full((6,), 255))
    assert empty.item() == 0.0 and empty.requires_grad


def test_lovasz_image_layout_equals_flat() -> None:
    torch.manual_seed(1)
    probs = torch.softmax(torch.randn(2, 4, 3, 5), dim=1)
    labels = torch.randint(0, 4, (2, 3, 5))
    flat = lovasz_softmax(probs.permute(0, 2, 3, 1).reshape(-1, 4), labels.reshape(-1))
    assert lovasz_softmax(probs, labels).item() == pytest.approx(flat.item(), abs=1e-6)


def test_cross_entropy_ignore() -> None:
    logits = torch.tensor([[2.0, 0.0], [0.0, 1.0], [5.0, -5.0]], requires_grad=True)
    labels = torch.tensor([0, 1, 255])
    lse = np.log(np.exp(2.0) + 1.0), np.log(1.0 + np.exp(1.0))
    expected = ((lse[0] - 2.0) + (lse[1] - 1.0)) / 2
    assert cross_entropy(logits, labels).item() == pytest.approx(expected, rel=1e-6)
    none = cross_entropy(logits, torch.full((3,), 255))
    assert none.item() == 0.0
    none.backward()
    assert torch.all(logits.grad == 0)


def _maxpool_np(x: np.ndarray, k: int) -> np.ndarray:
    r = (k - 1) // 2
    h, w = x.shape
    out = np.empty_like(x)
    for i in range(h):
        for j in range(w):
            out[i, j] = x[max(0, i - r) : i + r + 1, max(0, j - r) : j + r + 1].max()
    return out


def _boundary_loss_np(logits: np.ndarray, labels: np.ndarray, theta0: int, theta: int) -> float:
    """Straight transcription of the BF1 definition with explicit windows (one image at a time)."""
    b, c, _, _ = logits.shape
    eps = 1e-7
    losses = []
    for n in range(b):
        valid = labels[n] != 255
        e = np.exp(logits[n] - logits[n].max(0, keepdims=True))
        prob = e / e.sum(0, keepdims=True)
        for k in range(c):
            gt = ((labels[n] == k) & valid).astype(np.float64)
            pr = prob[k] * valid
            gt_b = (_maxpool_np(1 - gt, theta0) - (1 - gt)) * valid
            pr_b = (_maxpool_np(1 - pr, theta0) - (1 - pr)) * valid
            p = (pr_b * _maxpool_np(gt_b, theta)).sum() / (pr_b.sum() + eps)
            r = (_maxpool_np(pr_b, theta) * gt_b).sum() / (gt_b.sum() + eps)
            losses.append(1 - 2 * p * r / (p + r + eps))
    return float(np.mean(losses))


def test_boundary_loss_matches_definition() -> None:
    rng = np.random.default_rng(0)
    logits = rng.normal(size=(2, 3, 6, 9))
    labels = rng.integers(0, 3, size=(2, 6, 9))
    labels[0, :2, :3] = 255
    got = boundary_loss(torch.from_numpy(logits), torch.from_numpy(labels)).item()
    assert got == pytest.approx(_boundary_loss_np(logits, labels, 3, 5), abs=1e-9)
    got7 = boundary_loss(torch.from_numpy(logits), torch.from_numpy(labels), theta0=3, theta=7).item()
    assert got7 == pytest.approx(_boundary_loss_np(logits, labels, 3, 7), abs=1e-9)


def test_boundary_loss_hand_case_and_gradient() -> None:
    # a left half of class 0 and right half of class 1, predicted perfectly → BF1 = 1 for both classes
    labels = torch.zeros(1, 4, 6, dtype=torch.long)
    labels[:, :, 3:] = 1
    perfect = torch.nn.functional.one_hot(labels, 2).permute(0, 3, 1, 2).double() * 50
    assert boundary_loss(perfect, labels).item() == pytest.approx(0.0, abs=1e-6)
    # a prediction without any boundary (uniform class 0) has zero boundary precision/recall → loss 1
    flat = torch.zeros(1, 2, 4, 6, dtype=torch.float64)
    flat[:, 0] = 50
    assert boundary_loss(flat, labels).item() == pytest.approx(1.0, abs=1e-6)
    logits = torch.randn(1, 2, 4, 6, dtype=torch.float64, requires_grad=True)
    ignored = labels.clone()
    ignored[:, 0, 0] = 255
    loss = boundary_loss(logits, ignored)
    loss.backward()
    assert torch.isfinite(logits.grad).all() and logits.grad.abs().sum() > 0
    assert torch.all(logits.grad[0, :, 0, 0] == 0)  # an ignored pixel's logits do not matter
