"""polyline_encoder.masked_max: its hand-written backward against autograd through amax, ties included."""

from __future__ import annotations

import torch

from flows.model.polyline_encoder import masked_max


def _reference(x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    pooled = x.masked_fill(~valid[..., None], torch.finfo(x.dtype).min).amax(dim=-2)
    return torch.where(valid.any(-1, keepdim=True), pooled, torch.zeros_like(pooled))


def test_masked_max_values_and_gradients_equal_amax():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(3, 7, 6, 5, generator=g, dtype=torch.float64)
    x[0, 1, 2] = x[0, 1, 4]  # a tied maximum (duplicated point): amax splits the gradient over both
    x[1, 3] = 0.0  # all-equal channels
    valid = torch.rand(3, 7, 6, generator=g) > 0.3
    valid[0, 1, 2] = valid[0, 1, 4] = True
    valid[2, 5] = False  # a polyline without valid elements: output and gradient 0
    grad = torch.randn(3, 7, 5, generator=g, dtype=torch.float64)
    a = x.clone().requires_grad_()
    b = x.clone().requires_grad_()
    out, ref = masked_max(a, valid), _reference(b, valid)
    assert torch.equal(out, ref)
    out.backward(grad)
    ref.backward(grad)
    torch.testing.assert_close(a.grad, b.grad, rtol=0, atol=1e-15)
    assert not a.grad[2, 5].any() and not a.grad[~valid].any()
    assert (a.grad[0, 1, 2] != 0).any()  # the tie got its share


def test_masked_max_without_grad_is_the_same_op():
    x = torch.randn(4, 9, 3)
    valid = torch.rand(4, 9) > 0.5
    with torch.no_grad():
        assert torch.equal(masked_max(x, valid), _reference(x, valid))
