"""Set-level scoring block: self-attention across a target's candidates + cross-attention to memory."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from flows.model import native_ops
from flows.model.context import SceneContext
from flows.model.displacement_field import CrossAttentionBlock, memory_attention_mask
from flows.model.linear import Linear


class SelfAttentionBlock(nn.Module):
    """Pre-norm self-attention across the Q candidates of one target."""

    cpu_kernels: str = "native"  # native_kernels.CPU_KERNELS: inference's attention by the C kernel or torch's SDPA

    def __init__(self, dim: int, num_heads: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.num_heads, self.dropout = num_heads, dropout
        self.norm = nn.LayerNorm(dim)
        self.qkv = Linear(dim, 3 * dim)
        self.out = Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x [R, Q, H] -> [R, Q, H]."""
        R, Q, H = x.shape
        h = self.num_heads
        q, k, v = self.qkv(self.norm(x)).reshape(R, Q, 3, h, H // h).permute(2, 0, 3, 1, 4)
        if not (self.training and self.dropout > 0):
            return x + self.out(native_ops.attention(q, k, v, cpu_kernels=self.cpu_kernels).reshape(R, Q, H))
        attn = F.scaled_dot_product_attention(q, k, v, dropout_p=self.dropout)
        return x + self.out(attn.transpose(1, 2).reshape(R, Q, H))


class ScoringHead(nn.Module):
    """Confidence head S_i and rank head r_i over the refined candidates (paper eq. 20)."""

    def __init__(
        self,
        context_dim: int = 256,
        hidden_dim: int = 128,
        num_heads: int = 4,
        num_layers: int = 1,
        future_steps: int = 80,
        dropout: float = 0.0,
    ) -> None:
        super().__init__()
        self.traj_in = nn.Sequential(Linear(future_steps * 2 + 1, hidden_dim), nn.GELU(), Linear(hidden_dim, hidden_dim))
        self.ctx_in = Linear(context_dim, hidden_dim)
        self.self_blocks = nn.ModuleList(SelfAttentionBlock(hidden_dim, num_heads, dropout) for _ in range(num_layers))
        self.cross_blocks = nn.ModuleList(CrossAttentionBlock(hidden_dim, context_dim, num_heads, dropout) for _ in range(num_layers))
        self.norm = nn.LayerNorm(hidden_dim)
        self.conf_head = Linear(hidden_dim, 1)
        self.rank_head = Linear(hidden_dim, 1)

    def forward(
        self, candidates: torch.Tensor, init_logit: torch.Tensor, ctx: SceneContext
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """candidates [B, N, Q, T, 2] (normalised), init_logit [B, N, Q] -> (conf_logit, rank) [B, N, Q]."""
        B, N, Q, T, _ = candidates.shape
        x = torch.cat([candidates.reshape(B, N, Q, T * 2), init_logit[..., None]], dim=-1)
        h = self.traj_in(x) + self.ctx_in(ctx.target_context)[:, :, None, :]
        h = h.reshape(B * N, Q, -1)
        memory, mask = ctx.memory_rows()
        mask = memory_attention_mask(mask)
        for self_block, cross_block in zip(self.self_blocks, self.cross_blocks, strict=True):
            h = cross_block(self_block(h), memory, mask)
        h = self.norm(h)
        return self.conf_head(h).reshape(B, N, Q), self.rank_head(h).reshape(B, N, Q)
