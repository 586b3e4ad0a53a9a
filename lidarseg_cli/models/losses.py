"""Segmentation losses shared by the model families: cross-entropy, Lovász-softmax, boundary loss.

* :func:`cross_entropy` — ``F.cross_entropy`` with the ignore index excluded from the mean, and 0
  (not NaN) when every label is ignored.
* :func:`lovasz_softmax` — Berman et al. 2018: for each class, the per-point errors
  ``|1[y = c] − p_c|`` sorted in decreasing order, dotted with the gradient of the Lovász extension
  of the Jaccard loss; averaged over classes.
* :func:`supervised_loss` — one training step's loss of any model: a :class:`Segmentor`'s own
  ``training_loss``, else (a plain ``nn.Module`` stand-in) cross-entropy of its logits.
* :func:`boundary_loss` — the BF1 boundary loss of CENet / FRNet on image-shaped logits: soft
  boundary maps by max-pooling (``theta0``), extended by a second max-pool (``theta``), boundary
  precision / recall, loss ``1 − BF1`` averaged over images and classes.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from lidarseg_cli.data.batch import IGNORE_INDEX, PointBatch
from lidarseg_cli.errors import DataError
from lidarseg_cli.models.api import Segmentor

__all__ = ["boundary_loss", "cross_entropy", "lovasz_grad", "lovasz_softmax", "supervised_loss"]


def cross_entropy(
    logits: torch.Tensor,
    labels: torch.Tensor,
    ignore_index: int = IGNORE_INDEX,
    weight: torch.Tensor | None = None,
    label_smoothing: float = 0.0,
) -> torch.Tensor:
    """Mean cross-entropy over non-ignored labels; ``logits [N, C]`` or ``[B, C, H, W]``."""
    labels = labels.long()
    if not bool((labels != ignore_index).any()):
        return logits.sum() * 0.0
    return F.cross_entropy(logits, labels, weight=weight, ignore_index=ignore_index, label_smoothing=label_smoothing)


def lovasz_grad(gt_sorted: torch.Tensor) -> torch.Tensor:
    """Gradient of the Lovász extension of the Jaccard loss w.r.t. errors sorted in decreasing order.

    ``gt_sorted [P]`` is the 0/1 foreground indicator in that order. With ``G`` foreground points,
    ``J(k) = 1 − (G − fg in top k) / (G + background in top k)`` is the Jaccard loss when the top ``k``
    points are predicted wrong; entry ``k − 1`` of the result is ``J(k) − J(k − 1)`` (``J(0) = 0``).
    """
    gts = gt_sorted.sum()
    intersection = gts - gt_sorted.cumsum(0)
    union = gts + (1.0 - gt_sorted).cumsum(0)
    jaccard = 1.0 - intersection / union
    if gt_sorted.numel() > 1:
        jaccard = torch.cat([jaccard[:1], jaccard[1:] - jaccard[:-1]])
    return jaccard


def lovasz_softmax(
    probs: torch.Tensor,
    labels: torch.Tensor,
    ignore_index: int = IGNORE_INDEX,
    classes: str | Sequence[int] = "present",
) -> torch.Tensor:
    """Lovász-softmax loss of class probabilities ``probs [N, C]`` (or ``[B, C, H, W]``) and ``labels``.

    ``classes``: ``"present"`` averages over the classes occurring in the (non-ignored) labels,
    ``"all"`` over every class, or an explicit list of class ids. Returns 0 (with a gradient path)
    when nothing is left after removing ignored labels.
    """
    if probs.dim() == 4:
        c = probs.shape[1]
        probs = probs.permute(0, 2, 3, 1).reshape(-1, c)
        labels = labels.reshape(-1)
    elif probs.dim() != 2:
        raise ValueError(f"probs must be [N, C] or [B, C, H, W], got {tuple(probs.shape)}")
    labels = labels.reshape(-1).long()
    valid = labels != ignore_index
    probs, labels = probs[valid], labels[valid]
    if probs.numel() == 0:
        return probs.sum() * 0.0
    num_classes = probs.shape[1]
    if classes == "present":
        class_ids = torch.unique(labels).tolist()
    elif classes == "all":
        class_ids = list(range(num_classes))
    elif isinstance(classes, str):
        raise ValueError(f"classes must be 'present', 'all' or a list of ids, got {classes!r}")
    else:
        class_ids = list(classes)
    losses = []
    for c in class_ids:
        if c >= num_classes:  # a label outside the logits is not a class of this loss
            continue
        fg = (labels == c).to(probs.dtype)
        if classes == "present" and fg.sum() == 0:
            continue
        errors = (fg - probs[:, c]).abs()
        errors_sorted, perm = torch.sort(errors, descending=True)
        losses.append(torch.dot(errors_sorted, lovasz_grad(fg[perm])))
    if not losses:
        return probs.sum() * 0.0
    return torch.stack(losses).mean()


def _boundary(x: torch.Tensor, size: int) -> torch.Tensor:
    """Soft boundary map of a [B, C, H, W] soft mask: ``maxpool(1 − x) − (1 − x)``."""
    inv = 1.0 - x
    return F.max_pool2d(inv, kernel_size=size, stride=1, padding=(size - 1) // 2) - inv


def boundary_loss(
    logits_img: torch.Tensor,
    labels_img: torch.Tensor,
    ignore_index: int = IGNORE_INDEX,
    theta0: int = 3,
    theta: int = 5,
    eps: float = 1e-7,
) -> torch.Tensor:
    """BF1 boundary loss of image logits ``[B, C, H, W]`` against labels ``[B, H, W]``.

    Ignored pixels count as "no class" in both the one-hot ground truth and the softmax prediction,
    and boundary pixels that are themselves ignored are dropped, so an ignored region contributes
    symmetrically to prediction and ground truth. Loss = mean over (image, class) of ``1 − BF1``.
    """
    if theta0 % 2 == 0 or theta % 2 == 0:
        raise ValueError("theta0 and theta must be odd")
    b, c = logits_img.shape[:2]
    labels_img = labels_img.long()
    valid = (labels_img != ignore_index).unsqueeze(1).to(logits_img.dtype)
    safe = torch.where(labels_img == ignore_index, torch.zeros_like(labels_img), labels_img).clamp(0, c - 1)
    gt = F.one_hot(safe, c).permute(0, 3, 1, 2).to(logits_img.dtype) * valid
    pred = torch.softmax(logits_img, dim=1) * valid

    gt_b = _boundary(gt, theta0) * valid
    pred_b = _boundary(pred, theta0) * valid
    gt_b_ext = F.max_pool2d(gt_b, kernel_size=theta, stride=1, padding=(theta - 1) // 2)
    pred_b_ext = F.max_pool2d(pred_b, kernel_size=theta, stride=1, padding=(theta - 1) // 2)

    gt_b, pred_b = gt_b.reshape(b, c, -1), pred_b.reshape(b, c, -1)
    gt_b_ext, pred_b_ext = gt_b_ext.reshape(b, c, -1), pred_b_ext.reshape(b, c, -1)
    precision = (pred_b * gt_b_ext).sum(-1) / (pred_b.sum(-1) + eps)
    recall = (pred_b_ext * gt_b).sum(-1) / (gt_b.sum(-1) + eps)
    bf1 = 2 * precision * recall / (precision + recall + eps)
    return (1.0 - bf1).mean()


def supervised_loss(module: nn.Module, batch: PointBatch, ignore_index: int = IGNORE_INDEX) -> torch.Tensor:
    """The loss of one labelled batch: the segmentor contract's ``training_loss``.

    A plain ``nn.Module`` that is not a :class:`Segmentor` (a stand-in mapping a batch to logits)
    is supervised by cross-entropy over the non-ignored points.
    """
    if isinstance(module, Segmentor):
        return module.training_loss(batch)
    if batch.labels is None:
        raise DataError("a training batch needs labels")
    logits = module(batch)
    return F.cross_entropy(logits.float(), batch.labels, ignore_index=ignore_index)
