"""lidarseg: train, evaluate, benchmark and run LiDAR semantic-segmentation models."""

__version__ = "0.1.0"
