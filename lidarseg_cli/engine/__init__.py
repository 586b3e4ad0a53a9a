"""The training and evaluation engine: devices, checkpoints, the training loop and evaluation."""
