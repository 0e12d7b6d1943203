"""Stacked leaf layers on a member-folded batch equal each member's own layer on its block."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from flows.ensemble.stacked_layers import (
    PerMember,
    StackedConv1d,
    StackedEmbedding,
    StackedLayerNorm,
    StackedLinear,
)
from flows.ensemble.weight_groups import grouped_linear, weight_groups

G = 3


def _per_block(layers: list[nn.Module], x: torch.Tensor) -> torch.Tensor:
    return torch.cat([layer(xb) for layer, xb in zip(layers, x.chunk(G), strict=True)])


def _randomised(layers: list[nn.Module]) -> list[nn.Module]:
    with torch.no_grad():
        for layer in layers:
            for p in layer.parameters():
                p.normal_()
    return layers


@pytest.mark.parametrize("bias", [True, False])
def test_stacked_linear(bias):
    torch.manual_seed(0)
    layers = _randomised([nn.Linear(5, 7, bias=bias) for _ in range(G)])
    x = torch.randn(G * 4, 2, 5)
    torch.testing.assert_close(StackedLinear(layers)(x), _per_block(layers, x), atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("affine", [True, False])
def test_stacked_layer_norm(affine):
    torch.manual_seed(1)
    layers = _randomised([nn.LayerNorm(6, elementwise_affine=affine) for _ in range(G)])
    x = torch.randn(G * 5, 3, 6) * 4 + 2
    torch.testing.assert_close(StackedLayerNorm(layers)(x), _per_block(layers, x), atol=1e-5, rtol=1e-5)


def test_stacked_embedding():
    torch.manual_seed(2)
    layers = _randomised([nn.Embedding(4, 3) for _ in range(G)])
    index = torch.randint(0, 4, (G * 2, 5))
    assert torch.equal(StackedEmbedding(layers)(index), _per_block(layers, index))
    with pytest.raises(ValueError, match="padding_idx"):
        StackedEmbedding([nn.Embedding(4, 3, padding_idx=0) for _ in range(G)])


def test_stacked_conv1d_and_per_member():
    torch.manual_seed(3)
    layers = _randomised([nn.Conv1d(4, 5, 3, padding=1) for _ in range(G)])
    x = torch.randn(G * 2, 4, 9)
    ref = _per_block(layers, x)
    torch.testing.assert_close(StackedConv1d(layers)(x), ref, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(PerMember(layers)(x), ref, atol=1e-5, rtol=1e-5)


def test_weight_groups_and_grouped_linear():
    torch.manual_seed(4)
    w, b = torch.randn(7, 5), torch.randn(7)
    assert weight_groups(w, 2).shape == (1, 7, 5) and weight_groups(w[None].expand(G, -1, -1), 2).shape == (G, 7, 5)
    with pytest.raises(ValueError, match="stacked"):
        weight_groups(torch.randn(2, 2, 2, 2), 2)
    x = torch.randn(G * 4, 5)
    ws, bs = torch.randn(G, 7, 5), torch.randn(G, 7)
    ref = torch.cat([torch.nn.functional.linear(xb, ws[g], bs[g]) for g, xb in enumerate(x.chunk(G))])
    torch.testing.assert_close(grouped_linear(x, ws, bs), ref, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(grouped_linear(x, w[None], b[None]), torch.nn.functional.linear(x, w, b))
