"""Segmentation metrics: the point-level confusion matrix and the datasets' mIoU conventions."""

from lidarseg_cli.metrics.confusion import CONVENTIONS, ConfusionMatrix, SegMetrics, compute_metrics

__all__ = ["CONVENTIONS", "ConfusionMatrix", "SegMetrics", "compute_metrics"]
