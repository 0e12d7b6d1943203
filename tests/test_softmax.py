"""flows.model.softmax: the -inf-padded softmax of a short last axis equals torch.softmax (values, masks, gradients)."""

from __future__ import annotations

import pytest
import torch

from flows.model.softmax import VECTOR_AXIS, softmax_lastdim


@pytest.mark.parametrize("k", [1, 5, 12, VECTOR_AXIS - 1, VECTOR_AXIS, 33])
def test_equals_torch_softmax_with_masked_entries_and_gradients(k):
    g = torch.Generator().manual_seed(k)
    x = torch.randn(64, 3, k, generator=g) * 4
    x[::2, :, 0] = 30.0  # a dominant entry in half the rows: exp underflows elsewhere there
    if k > 2:
        x[::3, :, 1:3] = float("-inf")  # masked neighbours
    leaf_a, leaf_b = x.clone().requires_grad_(True), x.clone().requires_grad_(True)
    got, ref = softmax_lastdim(leaf_a), torch.softmax(leaf_b, dim=-1)
    assert got.shape == ref.shape == x.shape
    torch.testing.assert_close(got, ref, atol=2e-7, rtol=2e-7)  # the vector kernel's exp against the scalar loop's
    if k >= VECTOR_AXIS:
        assert torch.equal(got, ref)  # long axes: torch's own call
    assert torch.isfinite(got).all()
    if k > 2:
        assert (got[::3, :, 1:3] == 0).all() and (got[1::3, :, 1:3] > 0).any()
    weights = torch.linspace(-1, 1, x.numel()).reshape(x.shape)
    (got * weights).sum().backward()
    (ref * weights).sum().backward()
    torch.testing.assert_close(leaf_a.grad, leaf_b.grad, atol=1e-6, rtol=1e-6)


def test_float64_and_empty_rows():
    x = torch.randn(4, 7, dtype=torch.float64)
    torch.testing.assert_close(softmax_lastdim(x), torch.softmax(x, dim=-1), atol=1e-15, rtol=1e-15)
    assert softmax_lastdim(torch.zeros(0, 7)).shape == (0, 7)
    assert softmax_lastdim(torch.zeros(3, 0)).shape == (3, 0)
