"""Softmax over the last axis that stays vectorised on CPU when that axis is short.

torch's CPU softmax over the last axis runs its vector kernel only when the axis holds at least one
vector of floats (16 with AVX-512); a shorter axis, such as the demo config's 12 neighbours per
token, takes a scalar loop: 18-23 ns per element against 1.1-2.1 for 16-48 (one thread, 8192 x 8 x k,
docs/decisions.md). Padding such an axis to 16 with -inf gives the same softmax (exp(-inf) = 0
adds nothing to the sum) through the vector kernel.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

VECTOR_AXIS = 16  # floats per AVX-512 vector: torch's vector kernel needs an axis at least this long


def softmax_lastdim(x: torch.Tensor) -> torch.Tensor:
    """torch.softmax(x, -1) for x [..., k]; on CPU with k < VECTOR_AXIS through an -inf-padded axis ([..., k] view)."""
    k = x.shape[-1]
    if x.device.type != "cpu" or k >= VECTOR_AXIS or k == 0 or torch.compiler.is_compiling():
        return torch.softmax(x, dim=-1)
    return torch.softmax(F.pad(x, (0, VECTOR_AXIS - k), value=float("-inf")), dim=-1)[..., :k]


__all__ = ["VECTOR_AXIS", "softmax_lastdim"]
