"""An example lidarseg plugin: a per-point MLP model family, a jitter augmentation and a preset."""

__version__ = "0.1.0"
