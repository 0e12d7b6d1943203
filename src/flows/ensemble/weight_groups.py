"""Weights with a leading group axis G: G models of one architecture applied to G blocks of a batch.

A batch whose leading axis is G equal blocks (block g for model g, the "member-folded" batch of
an ensemble) runs through G stacked models in one pass: every weighted op applies weight g to
block g. The stacked leaf layers (flows.ensemble.stacked_layers) are built on these products.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def weight_groups(weight: torch.Tensor, ndim: int) -> torch.Tensor:
    """A weight of `ndim` dims (or `ndim + 1` with a leading group axis) as [G, ...]."""
    if weight.dim() == ndim:
        return weight.unsqueeze(0)
    if weight.dim() == ndim + 1:
        return weight
    raise ValueError(f"weight_groups: expected a {ndim}-d weight or a stacked {ndim + 1}-d one, got shape {tuple(weight.shape)}")


def grouped_linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
    """x [G * R, ..., in] (G blocks along the leading axes), weight [G, out, in], bias [G, out] -> [G * R, ..., out]."""
    if weight.shape[0] == 1:
        return F.linear(x, weight[0], None if bias is None else bias[0])
    return grouped_product(x, weight.transpose(1, 2), bias)


def grouped_product(x: torch.Tensor, weight_t: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
    """x [G * R, ..., in] @ weight_t [G, in, out] per block (+ bias [G, out]) -> [G * R, ..., out]."""
    G, in_dim, out_dim = weight_t.shape
    xg = x.reshape(G, -1, in_dim)  # [G, R', in]
    y = torch.bmm(xg, weight_t) if bias is None else torch.baddbmm(bias[:, None, :], xg, weight_t)
    return y.reshape(*x.shape[:-1], out_dim)
