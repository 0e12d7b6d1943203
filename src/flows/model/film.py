"""FiLM of the prior's mode queries: gamma_k, beta_k = W q_k + b; z_k = (1 + gamma_k) * h + beta_k."""

from __future__ import annotations

import torch

from flows.model.linear import Linear


class ModeFiLM(Linear):
    """Linear(H, 2H) from a mode query q_k to its FiLM parameters (gamma_k, beta_k), and the modulation."""

    def modulate(self, h: torch.Tensor, queries: torch.Tensor) -> torch.Tensor:
        """h [B, N, H], mode queries [K, H] -> z [B, N, K, H] with z_k = (1 + gamma_k) * h + beta_k."""
        gamma, beta = self(queries).chunk(2, dim=-1)  # [K, H] each
        return (1.0 + gamma) * h[:, :, None] + beta
