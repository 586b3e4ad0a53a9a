"""The built-in pure-PyTorch sparse-convolution backend (entry point ``native``)."""

from lidarseg_cli.backends.native import maps_numba
from lidarseg_cli.backends.native.backend import NativeBackend, backend
from lidarseg_cli.backends.native.kernel_map import KernelMap, build_strided, build_submanifold

__all__ = ["KernelMap", "NativeBackend", "backend", "build_strided", "build_submanifold", "maps_numba"]
