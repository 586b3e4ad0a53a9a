"""bench-backend times each precision on its own, float32 first, backends interleaved within it."""

from __future__ import annotations

import torch

from lidarseg_cli.bench.models import Runner, precision_groups


def _runner(name: str, amp: torch.dtype | None) -> tuple[dict[str, str], Runner]:
    model = torch.nn.Linear(1, 1)
    runner = Runner(name, None, model, torch.optim.SGD(model.parameters(), lr=0.1), amp, torch.device("cpu"))
    return {"backend": name}, runner


def test_float32_group_first_and_backend_order_kept_within_a_precision() -> None:
    runners = [
        _runner("native", None),
        _runner("native", torch.bfloat16),
        _runner("example-native", None),
        _runner("example-native", torch.bfloat16),
        _runner("spconv", None),
    ]
    groups = precision_groups(runners)
    assert [[(r.name, r.amp_dtype) for _, r in g] for g in groups] == [
        [("native", None), ("example-native", None), ("spconv", None)],
        [("native", torch.bfloat16), ("example-native", torch.bfloat16)],
    ]
    assert precision_groups([]) == []
