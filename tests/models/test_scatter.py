"""Segment reductions against a Python loop, with gradients."""

from __future__ import annotations

import pytest
import torch

from lidarseg_cli.models.scatter import scatter_max, scatter_mean, scatter_sum, segment_counts


def _loop(src: torch.Tensor, index: torch.Tensor, m: int, how: str) -> torch.Tensor:
    out = torch.zeros((m, *src.shape[1:]), dtype=src.dtype)
    for s in range(m):
        rows = [src[i] for i in range(src.shape[0]) if int(index[i]) == s]
        if not rows:
            continue
        stacked = torch.stack(rows)
        out[s] = {"sum": stacked.sum(0), "mean": stacked.mean(0), "max": stacked.max(0).values}[how]
    return out


@pytest.mark.parametrize("how", ["sum", "mean", "max"])
@pytest.mark.parametrize("shape", [(40,), (40, 3), (40, 2, 5)])
def test_against_loop(how: str, shape: tuple[int, ...]) -> None:
    g = torch.Generator().manual_seed(len(shape))
    src = torch.randn(*shape, generator=g, dtype=torch.float64) - 3.0  # negative: empty must stay 0, not max
    index = torch.randint(0, 12, (shape[0],), generator=g)
    index[index == 5] = 6  # segment 5 is empty
    fn = {"sum": scatter_sum, "mean": scatter_mean, "max": scatter_max}[how]
    got = fn(src, index, 14)
    assert got.shape == (14, *shape[1:])
    torch.testing.assert_close(got, _loop(src, index, 14, how))
    assert torch.all(got[5] == 0) and torch.all(got[12:] == 0)


def test_gradients() -> None:
    src = torch.tensor([[1.0, 5.0], [3.0, 2.0], [0.5, 0.5], [7.0, -1.0]], dtype=torch.float64, requires_grad=True)
    index = torch.tensor([0, 0, 1, 1])
    scatter_max(src, index, 3).sum().backward()
    assert src.grad.tolist() == [[0.0, 1.0], [1.0, 0.0], [0.0, 1.0], [1.0, 0.0]]
    src.grad = None
    scatter_mean(src, index, 3).sum().backward()
    assert src.grad.tolist() == [[0.5, 0.5]] * 4
    x = torch.randn(10, 3, dtype=torch.float64, requires_grad=True)
    idx = torch.tensor([0, 1, 1, 2, 2, 2, 3, 3, 3, 3])
    for fn in (scatter_sum, scatter_mean, scatter_max):
        assert torch.autograd.gradcheck(lambda t, f=fn: f(t, idx, 5), (x,))


def test_counts_and_bad_index() -> None:
    assert segment_counts(torch.tensor([0, 2, 2]), 4).tolist() == [1.0, 0.0, 2.0, 0.0]
    with pytest.raises(ValueError):
        scatter_sum(torch.zeros(3, 2), torch.zeros(4, dtype=torch.long), 2)
