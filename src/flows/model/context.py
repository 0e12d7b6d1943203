"""The scene encoder's output as consumed by the prior, the displacement field and the scorer."""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class SceneContext:
    """Per-token and per-target scene context (see docs/contracts.md section 5)."""

    tokens: torch.Tensor  # [B, L, D]
    token_pose: torch.Tensor  # [B, L, 3]
    token_mask: torch.Tensor  # [B, L]
    target_context: torch.Tensor  # [B, N, D]  (c of the paper)
    memory: torch.Tensor  # [B, N, Km, D]
    memory_mask: torch.Tensor  # [B, N, Km]
