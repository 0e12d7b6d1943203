"""Step-consistent displacement field s_psi(X_t, t, d, c) (paper 3.4, eqs. 12-16); d = 0 is v_phi."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from flows.model.context import SceneContext
from flows.model.embeddings import sinusoidal_embedding


def memory_attention_mask(memory_mask: torch.Tensor) -> torch.Tensor:
    """[B, N, Km] -> same, with every key allowed for rows without any valid key (padded targets; avoids NaN)."""
    return memory_mask | ~memory_mask.any(dim=-1, keepdim=True)


class CrossAttentionBlock(nn.Module):
    """Pre-norm cross-attention of Q query tokens to a target's memory, then an FFN."""

    def __init__(self, dim: int, memory_dim: int, num_heads: int, dropout: float = 0.0) -> None:
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"hidden dim {dim} not divisible by num_heads {num_heads}")
        self.num_heads = num_heads
        self.norm_q = nn.LayerNorm(dim)
        self.norm_m = nn.LayerNorm(memory_dim)
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(memory_dim, 2 * dim)
        self.out = nn.Linear(dim, dim)
        self.ffn = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, 2 * dim), nn.GELU(), nn.Dropout(dropout), nn.Linear(2 * dim, dim))
        self.dropout = dropout

    def forward(self, x: torch.Tensor, memory: torch.Tensor, memory_mask: torch.Tensor) -> torch.Tensor:
        """x [R, Q, H], memory [R, Km, Dm], memory_mask [R, Km] -> [R, Q, H]."""
        R, Q, H = x.shape
        h = self.num_heads
        q = self.q(self.norm_q(x)).reshape(R, Q, h, H // h).transpose(1, 2)
        k, v = self.kv(self.norm_m(memory)).reshape(R, -1, 2, h, H // h).permute(2, 0, 3, 1, 4)
        attn = F.scaled_dot_product_attention(
            q, k, v, attn_mask=memory_mask[:, None, None, :], dropout_p=self.dropout if self.training else 0.0
        )
        x = x + self.out(attn.transpose(1, 2).reshape(R, Q, H))
        return x + self.ffn(x)


class DisplacementField(nn.Module):
    """Per-candidate displacement over a fraction d of the remaining path; candidates never see each other."""

    def __init__(
        self,
        context_dim: int = 256,
        hidden_dim: int = 256,
        num_modes: int = 6,
        future_steps: int = 80,
        time_embed_dim: int = 64,
        num_heads: int = 8,
        num_layers: int = 2,
        dropout: float = 0.0,
    ) -> None:
        super().__init__()
        self.future_steps, self.time_embed_dim = future_steps, time_embed_dim
        self.traj_in = nn.Sequential(nn.Linear(future_steps * 2, hidden_dim), nn.GELU(), nn.Linear(hidden_dim, hidden_dim))
        # Index 0 is "no mode" (Gaussian base); mode k is index k + 1.
        self.mode_embedding = nn.Embedding(num_modes + 1, hidden_dim)
        self.cond_in = nn.Sequential(
            nn.Linear(hidden_dim * 2 + context_dim + 2 * time_embed_dim, hidden_dim), nn.GELU(), nn.Linear(hidden_dim, hidden_dim)
        )
        self.blocks = nn.ModuleList(CrossAttentionBlock(hidden_dim, context_dim, num_heads, dropout) for _ in range(num_layers))
        self.out_norm = nn.LayerNorm(hidden_dim)
        self.out = nn.Linear(hidden_dim, future_steps * 2)
        # Zero output at initialisation: an untrained field leaves the anchors where they are.
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(
        self, x_t: torch.Tensor, t: torch.Tensor, d: torch.Tensor, mode: torch.Tensor, ctx: SceneContext
    ) -> torch.Tensor:
        """x_t [B, N, Q, T, 2], t/d [B, N, Q], mode [B, N, Q] (-1 none) -> s [B, N, Q, T, 2]."""
        B, N, Q, T, _ = x_t.shape
        c = ctx.target_context[:, :, None, :].expand(B, N, Q, -1)
        feats = torch.cat(
            [
                self.traj_in(x_t.reshape(B, N, Q, T * 2)),
                self.mode_embedding(mode + 1),
                c,
                sinusoidal_embedding(t, self.time_embed_dim),
                sinusoidal_embedding(d, self.time_embed_dim),
            ],
            dim=-1,
        )
        h = self.cond_in(feats).reshape(B * N, Q, -1)
        memory = ctx.memory.reshape(B * N, ctx.memory.shape[2], -1)
        mask = memory_attention_mask(ctx.memory_mask).reshape(B * N, -1)
        for block in self.blocks:
            h = block(h, memory, mask)
        return self.out(self.out_norm(h)).reshape(B, N, Q, T, 2)
