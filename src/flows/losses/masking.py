"""Masked reductions shared by the loss terms (invalid steps and padded targets never count)."""

from __future__ import annotations

import torch


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of x over the True entries of mask (broadcast); 0 when mask is empty (keeps the graph)."""
    mask = mask.expand_as(x).to(x.dtype)
    return (x * mask).sum() / mask.sum().clamp(min=1.0)


def per_step_mean(x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """x [..., T, 2], valid [..., T] -> [...]: mean over valid (step, coordinate) elements."""
    v = valid.to(x.dtype)
    return (x * v[..., None]).sum((-1, -2)) / (2.0 * v.sum(-1)).clamp(min=1.0)


def ade(a: torch.Tensor, b: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """a, b [..., T, 2], valid [..., T] -> mean L2 distance over valid steps [...]."""
    v = valid.to(a.dtype)
    d = a - b
    if torch.is_grad_enabled() and d.requires_grad:
        dist = d.norm(dim=-1)  # its gradient is defined at d = 0, sqrt's is not
    else:
        # x and y apart: the field's trajectories are coordinate-major in memory, where a norm over the
        # size-2 axis is a strided reduction (~14x slower than these elementwise passes on the objective's
        # [B, N, Q, T, 2] candidates); the same sum of squares, rounded once more or less than the norm's
        dist = torch.sqrt(d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1])
    return (dist * v).sum(-1) / v.sum(-1).clamp(min=1.0)
