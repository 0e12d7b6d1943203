"""Anchor-rooted straight-line interpolant, velocity and consistency targets, and the (t, d) sampler.

Kept apart from the network: the field is just a callable s(x, t, d) here.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

Field = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]


def interpolant(a: torch.Tensor, y: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """X_t = (1 - t) A + t Y (eq. 8). a, y [..., T, 2], t [...] -> [..., T, 2]."""
    t = t[..., None, None]
    return (1.0 - t) * a + t * y


def velocity_target(a: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """u_t = Y - A, constant along the path (eq. 8)."""
    return y - a


def consistency_target(
    field: Field, x_t: torch.Tensor, t: torch.Tensor, d: torch.Tensor, d_token: torch.Tensor | None = None
) -> torch.Tensor:
    """Eq. 17: s_target = 1/2 s(X_t, t, d) + 1/2 s(X_t + d s(X_t, t, d), t + d, d). Call under no_grad with the EMA field.

    d_token, when given, is the step token the field is queried with (the update still moves by d):
    0 at the smallest level grounds the recursion on the trained velocity v = s(., 0).
    """
    tok = d if d_token is None else d_token
    s1 = field(x_t, t, tok)
    x_mid = x_t + d[..., None, None] * s1
    s2 = field(x_mid, t + d, tok)
    return 0.5 * (s1 + s2)


def consistency_step_tokens(num_levels: int) -> tuple[float, ...]:
    """The student's jump tokens 2d for d in {1/2, ..., 1/2^m}: (1, 1/2, ..., 1/2^(m-1)), largest first."""
    return tuple(0.5**j for j in range(num_levels))


@dataclass
class StepSample:
    """Flow time, the student's step token and the teacher's half step, per training pair."""

    t: torch.Tensor  # [...]
    d_student: torch.Tensor  # [...]: 0 for flow pairs, 2d for consistency pairs
    d_half: torch.Tensor  # [...]: d for consistency pairs, 0 for flow pairs
    is_consistency: torch.Tensor  # [...] bool


def sample_steps(
    shape: tuple[int, ...],
    consistency_fraction: float,
    num_levels: int,
    device: torch.device,
    generator: torch.Generator | None = None,
) -> StepSample:
    """Flow pairs: t ~ U[0, 1], d = 0. Consistency pairs (fraction): d ~ {1/2, ..., 1/2^m}, t ~ U[0, 1 - 2d]."""
    if not 0.0 <= consistency_fraction <= 1.0:
        raise ValueError(f"loss.consistency_fraction must be in [0, 1], got {consistency_fraction}")
    if num_levels < 1:
        raise ValueError(f"loss.consistency_levels must be >= 1, got {num_levels}")
    u = torch.rand(shape, generator=generator, device=device)
    is_cons = torch.rand(shape, generator=generator, device=device) < consistency_fraction
    level = torch.randint(1, num_levels + 1, shape, generator=generator, device=device)
    d = torch.pow(0.5, level.float())
    t = torch.where(is_cons, u * (1.0 - 2.0 * d), u)
    zero = torch.zeros_like(d)
    return StepSample(t=t, d_student=torch.where(is_cons, 2.0 * d, zero), d_half=torch.where(is_cons, d, zero), is_consistency=is_cons)
