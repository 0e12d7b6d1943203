"""Sinusoidal embeddings of the flow time t and the step size d, and small shared blocks."""

from __future__ import annotations

import math

import torch
from torch import nn

from flows.model.dropout import Dropout
from flows.model.linear import Linear


def sinusoidal_embedding(x: torch.Tensor, dim: int, scale: float = 1000.0, max_period: float = 10000.0) -> torch.Tensor:
    """[...] scalars in [0, 1] -> [..., dim] sin/cos features (x scaled so small d stay distinguishable)."""
    if dim % 2:
        raise ValueError(f"sinusoidal_embedding: dim must be even, got {dim}")
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=x.device, dtype=torch.float32) / half)
    args = (x.float() * scale)[..., None] * freqs
    return torch.cat([torch.sin(args), torch.cos(args)], dim=-1)


class ResidualMLP(nn.Module):
    """Pre-norm residual MLP blocks: x + W2 act(W1 LN(x))."""

    def __init__(self, dim: int, num_layers: int, hidden_dim: int | None = None, dropout: float = 0.0) -> None:
        super().__init__()
        hidden_dim = hidden_dim or dim
        self.blocks = nn.ModuleList(
            nn.Sequential(
                nn.LayerNorm(dim),
                Linear(dim, hidden_dim),
                nn.GELU(),
                Dropout(dropout),
                Linear(hidden_dim, dim),
            )
            for _ in range(num_layers)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """[..., dim] -> [..., dim]."""
        for block in self.blocks:
            x = x + block(x)
        return x
