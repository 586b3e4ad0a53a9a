"""The shared AdamW: torch's fused kernel where allowed, the same update as the per-tensor loop."""

from __future__ import annotations

import torch

from lidarseg_cli.engine.optim import adamw


def params(seed: int = 0) -> list[torch.nn.Parameter]:
    g = torch.Generator().manual_seed(seed)
    return [torch.nn.Parameter(torch.randn(shape, generator=g)) for shape in [(27, 32, 32), (32,), (19, 96)]]


def test_cpu_parameters_get_the_fused_step_and_the_same_update_as_the_loop() -> None:
    fused_params, loop_params = params(), params()
    fused = adamw(fused_params, lr=1e-2, weight_decay=0.05)
    loop = torch.optim.AdamW(loop_params, lr=1e-2, weight_decay=0.05)
    assert fused.param_groups[0]["fused"] is True
    g = torch.Generator().manual_seed(1)
    for _ in range(5):
        for a, b in zip(fused_params, loop_params, strict=True):
            a.grad = torch.randn(a.shape, generator=g)
            b.grad = a.grad.clone()
        fused.step()
        loop.step()
    for a, b, start in zip(fused_params, loop_params, params(), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-6)
        assert float((a.detach() - start.detach()).abs().max()) > 1e-3  # five steps moved every tensor


def test_parameters_without_a_fused_kernel_get_the_loop() -> None:
    meta = [torch.nn.Parameter(torch.empty(3, device="meta"))]
    assert not adamw(meta, lr=1e-3).param_groups[0]["fused"]
    ints = [torch.nn.Parameter(torch.zeros(3, dtype=torch.int64), requires_grad=False)]
    assert not adamw(ints, lr=1e-3).param_groups[0]["fused"]


def test_a_state_saved_by_the_loop_resumes_in_the_fused_optimizer() -> None:
    """Checkpoints written before the fused default load and keep training (with their saved settings)."""
    old_params = params()
    old = torch.optim.AdamW(old_params, lr=1e-3)
    for p in old_params:
        p.grad = torch.ones_like(p)
    old.step()
    new_params = [torch.nn.Parameter(p.detach().clone()) for p in old_params]
    new = adamw(new_params, lr=1e-3)
    new.load_state_dict(old.state_dict())
    for p in new_params:
        p.grad = torch.ones_like(p)
    new.step()
    assert all(bool(torch.isfinite(p).all()) for p in new_params)
