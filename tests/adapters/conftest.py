"""Fixtures of the adapter tests: the real scan and a fixed thread count.

The parity checks themselves (``assert_op_parity``, ``assert_minkunet_parity``) live in
``tests/helpers.py``.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
import torch
from helpers import kitti_scan


@pytest.fixture(scope="module")
def points() -> torch.Tensor:
    """SemanticKITTI 00/000000, the real scan of ``tests/data``."""
    return torch.from_numpy(np.fromfile(kitti_scan(0), dtype=np.float32).reshape(-1, 4))


@pytest.fixture(autouse=True)
def two_threads() -> Iterator[None]:
    """Every adapter test runs at 2 torch threads (thread-count bugs only show with more than one)."""
    previous = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(previous)
