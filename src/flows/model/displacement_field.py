"""Step-consistent displacement field s_psi(X_t, t, d, c) (paper 3.4, eqs. 13-19); d = 0 is v_phi."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from flows.model.context import SceneContext
from flows.model.dropout import Dropout
from flows.model.embeddings import sinusoidal_embedding
from flows.model.linear import Linear
from flows.model.path_memory import PathMemory
from flows.model.trajectory_basis import SplineHead, basis_projection

PARAMETRIZATIONS = ("displacement", "endpoint")
ENDPOINT_REFERENCES = ("start", "zero")
# 1 - t is clamped here in the endpoint form s = (Y_hat - X_t) / (1 - t): no query reaches it
# (inference and L_cons use 1 - t >= 1/32), only flow pairs drawn within 1e-2 of t = 1.
MIN_REMAINING = 1e-2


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
        self.q = Linear(dim, dim)
        self.kv = Linear(memory_dim, 2 * dim)
        self.out = Linear(dim, dim)
        self.ffn = nn.Sequential(nn.LayerNorm(dim), Linear(dim, 2 * dim), nn.GELU(), Dropout(dropout), Linear(2 * dim, dim))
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
    """s_psi(X_t, t, d, c) per candidate (eq. 13); candidates never see each other.

    Inputs of each candidate: its trajectory X_t (normalised, flattened), its query identity (one
    learned embedding per candidate slot, the decoder's N_q query tokens of eq. 20, so candidates
    from one base sample still differ), the target context c, and sinusoidal t and d embeddings.
    It attends over the target's memory (tokens nearest the agent) and, with `path_neighbors` > 0,
    over its path memory (tokens nearest to waypoints of X_t, flows.model.path_memory). The head
    emits `output_control_points` control points of a cubic B-spline over the T steps (0: a raw
    T x 2 linear output).

    `parametrization` says what the head's output h is:
    - 'displacement': h is s itself (the displacement per unit step);
    - 'endpoint': h is the predicted end of the path, Y_hat = R + h, and the displacement follows
      as s = (Y_hat - X_t) / (1 - t), so one jump d moves X_t the fraction d / (1 - t) of the way to
      Y_hat and a one-step output (t = 0, d = 1) is Y_hat itself. R (`endpoint_reference`) is the
      path's start projected onto the head's basis ('start': the anchor's smooth part) or 0
      ('zero': for a N(0, I) start, which then never has to be cancelled by the head). With the
      spline head a one-step output is therefore smooth whatever the anchor's roughness.
    """

    def __init__(
        self,
        context_dim: int = 256,
        hidden_dim: int = 256,
        num_candidates: int = 6,
        future_steps: int = 80,
        time_embed_dim: int = 64,
        num_heads: int = 8,
        num_layers: int = 2,
        dropout: float = 0.0,
        path_neighbors: int = 4,
        path_waypoints: tuple[int, ...] | list[int] = (9, 29, 49, 79),
        output_control_points: int = 16,
        start_conditioning: bool = True,
        parametrization: str = "displacement",
        endpoint_reference: str = "start",
    ) -> None:
        super().__init__()
        if parametrization not in PARAMETRIZATIONS:
            raise ValueError(f"field.parametrization: expected one of {PARAMETRIZATIONS}, got {parametrization!r}")
        if endpoint_reference not in ENDPOINT_REFERENCES:
            raise ValueError(f"field.endpoint_reference: expected one of {ENDPOINT_REFERENCES}, got {endpoint_reference!r}")
        self.parametrization, self.endpoint_reference = parametrization, endpoint_reference
        self.future_steps, self.time_embed_dim = future_steps, time_embed_dim
        self.num_candidates = int(num_candidates)
        self.traj_in = nn.Sequential(Linear(future_steps * 2, hidden_dim), nn.GELU(), Linear(hidden_dim, hidden_dim))
        self.query_embedding = nn.Embedding(self.num_candidates, hidden_dim)
        # The path's start (the anchor A, or the N(0, I) draw) as conditioning: with it the field
        # need not rebuild the prior to know where X_t's path began (X_t - A = t (Y - A)).
        self.start_in = (nn.Sequential(Linear(future_steps * 2, hidden_dim), nn.GELU(), Linear(hidden_dim, hidden_dim))
                         if start_conditioning else None)
        n_traj = 3 if start_conditioning else 2
        self.cond_in = nn.Sequential(
            Linear(hidden_dim * n_traj + context_dim + 2 * time_embed_dim, hidden_dim), nn.GELU(), Linear(hidden_dim, hidden_dim)
        )
        bad = [w for w in path_waypoints if not 0 <= int(w) < future_steps]
        if path_neighbors > 0 and bad:
            raise ValueError(f"field.path_waypoints: steps {bad} outside [0, {future_steps})")
        self.path = PathMemory(context_dim, [int(w) for w in path_waypoints], path_neighbors) if path_neighbors > 0 else None
        self.blocks = nn.ModuleList(CrossAttentionBlock(hidden_dim, context_dim, num_heads, dropout) for _ in range(num_layers))
        self.out_norm = nn.LayerNorm(hidden_dim)
        # Zero output at initialisation: an untrained field leaves the anchors where they are.
        if output_control_points > 0:
            self.out = SplineHead(hidden_dim, min(output_control_points, future_steps), future_steps)
            projection = basis_projection(self.out.basis)
        else:
            projection = torch.eye(future_steps)
            self.out = Linear(hidden_dim, future_steps * 2)
            nn.init.zeros_(self.out.weight)
            nn.init.zeros_(self.out.bias)
        self.register_buffer("reference_projection", projection, persistent=False)  # [T, T]

    @property
    def endpoint(self) -> bool:
        """True when the head predicts the path's end (Y_hat) rather than the displacement."""
        return self.parametrization == "endpoint"

    def loss_weight(self, t: torch.Tensor) -> torch.Tensor:
        """Weight of a squared displacement error at flow time t [...]: (1 - t)^2 for an endpoint field,
        which makes it the squared error of Y_hat (s - u = (Y_hat - Y) / (1 - t)); 1 otherwise."""
        if not self.endpoint:
            return torch.ones_like(t)
        return (1.0 - t).clamp_min(MIN_REMAINING).square()

    def _displacement(self, h: torch.Tensor, x_t: torch.Tensor, t: torch.Tensor, start: torch.Tensor | None) -> torch.Tensor:
        """The head's output h [B, N, Q, T, 2] as the displacement s (see `parametrization`)."""
        if not self.endpoint:
            return h
        end = h
        if self.endpoint_reference == "start":
            if start is None:
                raise ValueError("DisplacementField: the 'start' endpoint reference needs the path's start X_0")
            end = h + torch.einsum("bnqtj,ts->bnqsj", start, self.reference_projection.to(h.dtype))
        remaining = (1.0 - t).clamp_min(MIN_REMAINING)[..., None, None]
        return (end - x_t) / remaining

    def _memory(self, x_t: torch.Tensor, ctx: SceneContext) -> tuple[torch.Tensor, torch.Tensor]:
        """Keys of each query row: without path memory the target memory [B*N, Km, D], shared by its Q
        candidates; with it, per candidate the target memory then its path memory [B*N*Q, Km + W*k, D]."""
        B, N, Q = x_t.shape[:3]
        if self.path is None:
            mask = memory_attention_mask(ctx.memory_mask).reshape(B * N, -1)
            return ctx.memory.reshape(B * N, ctx.memory.shape[2], -1), mask
        if ctx.pool is None or ctx.traj_std is None or ctx.pool.shape[2] == 0:
            raise ValueError("DisplacementField: path memory needs the encoder's pool (model.encoder.pool_size > 0) "
                             "and the trajectory normalisation in the context")
        traj_m = x_t * ctx.traj_std[:, :, None] + ctx.traj_mean[:, :, None]  # [B, N, Q, T, 2] metres
        path, path_mask = self.path(traj_m, ctx.pool, ctx.pool_pose, ctx.pool_mask)  # [B, N, Q, W*k, D]
        mem = torch.cat([ctx.memory[:, :, None].expand(-1, -1, Q, -1, -1), path], dim=3)
        mask = torch.cat([ctx.memory_mask[:, :, None].expand(-1, -1, Q, -1), path_mask], dim=3)
        M = mem.shape[3]
        return mem.reshape(B * N * Q, M, -1), memory_attention_mask(mask.reshape(B * N * Q, M))

    def forward(
        self, x_t: torch.Tensor, t: torch.Tensor, d: torch.Tensor, slot: torch.Tensor, ctx: SceneContext,
        start: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """x_t [B, N, Q, T, 2], t/d [B, N, Q], slot [B, N, Q] candidate index in [0, num_candidates),
        start [B, N, Q, T, 2] the path's start X_0 (needed with start_conditioning) -> s [B, N, Q, T, 2]."""
        B, N, Q, T, _ = x_t.shape
        c = ctx.target_context[:, :, None, :].expand(B, N, Q, -1)
        parts = [self.traj_in(x_t.reshape(B, N, Q, T * 2)), self.query_embedding(slot)]
        if self.start_in is not None:
            if start is None:
                raise ValueError("DisplacementField: start_conditioning needs the path's start X_0")
            parts.append(self.start_in(start.reshape(B, N, Q, T * 2)))
        feats = torch.cat(
            [*parts, c, sinusoidal_embedding(t, self.time_embed_dim), sinusoidal_embedding(d, self.time_embed_dim)], dim=-1
        )
        memory, mask = self._memory(x_t, ctx)
        # Q queries over a target's shared keys, or one query per row when each candidate has its own.
        h = self.cond_in(feats)
        h = h.reshape(memory.shape[0], -1, h.shape[-1])
        for block in self.blocks:
            h = block(h, memory, mask)
        out = self.out(self.out_norm(h)).reshape(B, N, Q, T, 2)
        return self._displacement(out, x_t, t, start)
