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


def squared_norm(d: torch.Tensor) -> torch.Tensor:
    """x^2 + y^2 of d [..., 2] -> [...] (the values of d.pow(2).sum(-1)), the two coordinates apart."""
    # the field's and the prior's trajectories are coordinate-major in memory, where a reduction over the
    # size-2 axis is strided: ~14x slower than these elementwise passes on the objective's [B, N, Q, T, 2]
    return d[..., 0].square() + d[..., 1].square()


def ade(a: torch.Tensor, b: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """a, b [..., T, 2], valid [..., T] -> mean L2 distance over valid steps [...]."""
    v = valid.to(a.dtype)
    d = a - b
    if torch.is_grad_enabled() and d.requires_grad:
        dist = d.norm(dim=-1)  # its gradient is defined at d = 0, sqrt's is not
    else:
        dist = squared_norm(d).sqrt()  # the norm's sum of squares, rounded once more or less than the norm
    return (dist * v).sum(-1) / v.sum(-1).clamp(min=1.0)
