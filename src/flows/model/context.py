"""The scene encoder's output as consumed by the prior, the displacement field and the scorer."""

from __future__ import annotations

from dataclasses import dataclass, fields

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
    # The displacement field's path pool (P = 0 without one) and the per-target trajectory
    # normalisation that maps the field's normalised candidates to metres (FlowsModel.encode).
    pool: torch.Tensor | None = None  # [B, N, P, D]
    pool_pose: torch.Tensor | None = None  # [B, N, P, 5] target frame
    pool_mask: torch.Tensor | None = None  # [B, N, P]
    traj_mean: torch.Tensor | None = None  # [B, N, T, 2] metres
    traj_std: torch.Tensor | None = None  # [B, N, T, 2] metres

    PER_TARGET = ("target_context", "memory", "memory_mask", "pool", "pool_pose", "pool_mask", "traj_mean", "traj_std")

    def per_target(self, select) -> SceneContext:
        """A context of per-target rows only: `select` maps each [B, N, ...] field to its rows; token fields are emptied."""
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        out.update(tokens=self.tokens[:0], token_pose=self.token_pose[:0], token_mask=self.token_mask[:0])
        for name in self.PER_TARGET:
            if out[name] is not None:
                out[name] = select(out[name])
        return SceneContext(**out)

    def memory_rows(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The memory as one row per target: (memory [B*N, Km, D], memory_mask [B*N, Km])."""
        B, N, Km = self.memory_mask.shape
        memory = self.memory.reshape(B * N, Km, -1)
        if not torch.is_grad_enabled():
            # a view taken under no_grad of a context that records gradients says requires_grad with no
            # grad_fn, which module-input hooks (FlopCounterMode's module tracker) cannot handle
            memory = memory.detach()
        return memory, self.memory_mask.reshape(B * N, Km)

    def map(self, fn) -> SceneContext:
        """Every tensor field through `fn` (e.g. detach)."""
        return SceneContext(**{f.name: None if getattr(self, f.name) is None else fn(getattr(self, f.name)) for f in fields(self)})
