"""Smooth output basis for trajectories: clamped uniform cubic B-splines over the T future steps.

A head that emits C control points per coordinate and maps them through this fixed basis can
only produce C^2-smooth curves, so a one-step output is never rougher than its basis allows.
"""

from __future__ import annotations

import torch
from torch import nn

from flows.model.linear import Linear


def bspline_basis(num_control: int, num_steps: int, degree: int = 3) -> torch.Tensor:
    """[num_control, num_steps] values of the clamped uniform B-splines of `degree` at the steps (Cox-de Boor).

    Rows sum to one at every step (partition of unity); the first and last control points are the
    curve's end points.
    """
    if num_control < degree + 1:
        raise ValueError(f"bspline_basis: need num_control >= degree + 1 = {degree + 1}, got {num_control}")
    inner = num_control - degree - 1
    knots = torch.cat([
        torch.zeros(degree), torch.linspace(0.0, 1.0, inner + 2, dtype=torch.float64), torch.ones(degree)
    ]).double()  # [num_control + degree + 1]
    u = torch.linspace(0.0, 1.0, num_steps, dtype=torch.float64)
    # degree 0: indicator of each knot span (the last span is closed so u = 1 has a value)
    n = torch.zeros(len(knots) - 1, num_steps, dtype=torch.float64)
    for i in range(len(knots) - 1):
        if knots[i + 1] > knots[i]:
            upper = (u < knots[i + 1]) | ((knots[i + 1] == 1.0) & (u == 1.0))
            n[i] = ((u >= knots[i]) & upper).double()
    for p in range(1, degree + 1):
        nxt = torch.zeros(len(knots) - 1 - p, num_steps, dtype=torch.float64)
        for i in range(len(knots) - 1 - p):
            left_den, right_den = knots[i + p] - knots[i], knots[i + p + 1] - knots[i + 1]
            if left_den > 0:
                nxt[i] += (u - knots[i]) / left_den * n[i]
            if right_den > 0:
                nxt[i] += (knots[i + p + 1] - u) / right_den * n[i + 1]
        n = nxt
    return n.float()  # [num_control, num_steps]


def basis_projection(basis: torch.Tensor) -> torch.Tensor:
    """[T, T] least-squares projection onto the span of `basis` [C, T]: x [..., T] @ P is the nearest curve of the basis."""
    b = basis.double()
    return (b.T @ torch.linalg.solve(b @ b.T, b)).float()


class SplineHead(nn.Module):
    """Linear map from features to C control points per coordinate, then the fixed cubic B-spline basis."""

    def __init__(self, in_dim: int, num_control: int, num_steps: int, zero_init: bool = True) -> None:
        super().__init__()
        self.num_control, self.num_steps = num_control, num_steps
        self.proj = Linear(in_dim, num_control * 2)
        self.register_buffer("basis", bspline_basis(num_control, num_steps), persistent=False)  # [C, T]
        if zero_init:
            nn.init.zeros_(self.proj.weight)
            nn.init.zeros_(self.proj.bias)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        """h [..., in_dim] -> trajectory [..., T, 2]."""
        ctrl = self.proj(h).reshape(*h.shape[:-1], self.num_control, 2)  # [..., C, 2]
        return torch.einsum("...cj,ct->...tj", ctrl, self.basis.to(ctrl.dtype))
