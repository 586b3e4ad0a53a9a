"""KNN post-processing: exact on hand cases, reproduces winners and repairs occluded points on a real scan."""

from __future__ import annotations

import numpy as np
import torch
from helpers import KITTI_SEQ, require_test_data

from lidarseg_cli.datasets.semantickitti import INFO
from lidarseg_cli.models.knn import gaussian_window, knn_labels, knn_votes
from lidarseg_cli.transforms.projection import range_projection

SCANS = require_test_data(KITTI_SEQ)


def test_gaussian_window() -> None:
    g = gaussian_window(7, 1.0)
    assert g.shape == (49,) and abs(g.sum().item() - 1) < 1e-6 and int(g.argmax()) == 24
    assert torch.allclose(g.view(7, 7), g.view(7, 7).T)


def test_hand_case_votes() -> None:
    # 1 x 5 x 5 image; the point at pixel (2, 2) has range 10. Its neighbours at range 10.5 carry class 1,
    # the far ones (range 30, beyond the 2 m cutoff) class 2; the pixel itself predicts class 0.
    rng = torch.full((1, 5, 5), 30.0)
    lab = torch.full((1, 5, 5), 2)
    for y, x in [(1, 1), (1, 2), (2, 1), (3, 3), (2, 3)]:
        rng[0, y, x], lab[0, y, x] = 10.5, 1
    rng[0, 2, 2], lab[0, 2, 2] = 10.0, 0
    rng[0, 0, 0] = -1  # empty
    one = torch.zeros(1, dtype=torch.long)
    votes = knn_votes(rng, lab, torch.tensor([10.0]), one, one + 2, one + 2, num_classes=3, k=7, search=5)
    assert votes.tolist() == [[1.0, 5.0, 0.0]]  # the centre + five near neighbours; far ones cut off
    # an occluded point far behind (range 30.2) sees the class-2 background instead
    votes = knn_votes(rng, lab, torch.tensor([30.2]), one, one + 2, one + 2, num_classes=3, k=7, search=5)
    assert votes[0, 2] >= 5 and votes[0, 1] == 0
    assert knn_labels(rng, lab, torch.tensor([30.2]), one, one + 2, one + 2, 3, k=7, search=5).tolist() == [2]
    # at the image border the padding is empty, never a vote
    votes = knn_votes(rng, lab, torch.tensor([30.0]), one, one, one + 4, num_classes=3, k=9, search=3)
    assert votes.sum().item() <= 6


def test_real_scan_winners_kept_and_occluded_points_repaired() -> None:
    points = np.fromfile(SCANS / "velodyne" / "000000.bin", dtype=np.float32).reshape(-1, 4)
    raw = np.fromfile(SCANS / "labels" / "000000.label", dtype=np.uint32) & 0xFFFF
    labels = torch.from_numpy(INFO.raw_to_train[raw].astype(np.int64))
    r = range_projection(points[:, :3], points[:, 3], 64, 512)
    pix_label = torch.full((64, 512), 255)  # empty pixels never vote (range −1), ignored ones abstain
    pix_label[r.mask] = labels[r.proj_index[r.mask]]
    pb = torch.zeros_like(r.px)
    pred = knn_labels(r.proj_range[None], pix_label[None], r.depth, pb, r.py, r.px, num_classes=19)
    naive = pix_label[r.py, r.px]  # every point takes its pixel's label
    win = r.winners()
    valid = labels != 255
    acc = lambda p, m: (p[m & valid] == labels[m & valid]).float().mean().item()  # noqa: E731
    assert acc(pred, win) > 0.97  # the winners keep (almost always) their own pixel label
    occluded = ~win
    assert occluded.sum() > 50_000  # 124 k points into 32 k pixels: most points are hidden
    assert acc(pred, occluded) > acc(naive, occluded) + 0.005, (acc(pred, occluded), acc(naive, occluded))
    votes = knn_votes(r.proj_range[None], pix_label[None], r.depth, pb, r.py, r.px, num_classes=19)
    assert votes.sum(1).max() <= 7 and (votes.sum(1)[valid & win] >= 1).all()  # a labelled winner votes for itself
