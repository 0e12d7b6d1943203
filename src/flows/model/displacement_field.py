"""Step-consistent displacement field s_psi(X_t, t, d, c) (paper 3.4, eqs. 13-19); d = 0 is v_phi."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from flows.model import native_ops, product_kernels
from flows.model.context import SceneContext
from flows.model.dropout import Dropout
from flows.model.embeddings import sinusoidal_embedding
from flows.model.linear import Linear
from flows.model.local_attention import PoseProjection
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


class KeyValueProjection(PoseProjection):
    """A cross-attention block's memory projection [W_k; W_v] m + [b_k; b_v] (memory_dim -> 2 dim). Per-query keys
    take the encoder's factored products from it (PoseProjection: W_k^T q, and W_v mix + (sum_j w_j) b_v) and the
    key bias term, which the encoder's softmax cancels but one shared with projected keys does not."""

    def key_bias(self, q: torch.Tensor) -> torch.Tensor:
        """q [n, h, dh] -> q . b_k per head [n, h, 1]."""
        _, h, dh = q.shape
        return (q * self.bias[: h * dh].reshape(h, dh)).sum(-1, keepdim=True)


class CrossAttentionBlock(nn.Module):
    """Pre-norm cross-attention of Q query tokens to a target's memory, then an FFN."""

    cpu_kernels: str = "native"  # native_kernels.CPU_KERNELS: the own keys' norm and scores, the shared keys' attention by C kernels or torch

    def __init__(self, dim: int, memory_dim: int, num_heads: int, dropout: float = 0.0) -> None:
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"hidden dim {dim} not divisible by num_heads {num_heads}")
        self.num_heads = num_heads
        self.norm_q = nn.LayerNorm(dim)
        self.norm_m = nn.LayerNorm(memory_dim)
        self.q = Linear(dim, dim)
        self.kv = KeyValueProjection(memory_dim, 2 * dim)
        self.out = Linear(dim, dim)
        self.ffn = nn.Sequential(nn.LayerNorm(dim), Linear(dim, 2 * dim), nn.GELU(), Dropout(dropout), Linear(2 * dim, dim))
        self.dropout = dropout

    def forward(
        self, x: torch.Tensor, memory: torch.Tensor, memory_mask: torch.Tensor,
        path: torch.Tensor | None = None, path_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """x [R, Q, H], memory [R, Km, Dm] shared by a row's Q queries, memory_mask [R, Km] -> [R, Q, H].

        With path [R * Q, W, Dm] and path_mask [R * Q, W], query q of row r also attends to its own
        W path keys: one softmax over [its row's Km keys, its W keys] (rows where no key is valid
        attend to all of them, as memory_attention_mask).
        """
        if path is None:
            return self._shared_keys(x, memory, memory_attention_mask(memory_mask))
        return self._shared_and_own_keys(x, memory, memory_mask, path, path_mask)

    def _shared_keys(self, x: torch.Tensor, memory: torch.Tensor, allowed: torch.Tensor) -> torch.Tensor:
        R, Q, H = x.shape
        h = self.num_heads
        q = self.q(self.norm_q(x)).reshape(R, Q, h, H // h).transpose(1, 2)
        k, v = self.kv(self.norm_m(memory)).reshape(R, -1, 2, h, H // h).permute(2, 0, 3, 1, 4)
        if self.training and self.dropout > 0:
            attn = F.scaled_dot_product_attention(q, k, v, attn_mask=allowed[:, None, None, :], dropout_p=self.dropout)
            attn = attn.transpose(1, 2)
        else:
            attn = native_ops.attention(q, k, v, allowed, self.cpu_kernels)  # [R, Q, h, dh]
        x = x + self.out(attn.reshape(R, Q, H))
        return x + self.ffn(x)

    def _shared_and_own_keys(
        self, x: torch.Tensor, memory: torch.Tensor, memory_mask: torch.Tensor, path: torch.Tensor, path_mask: torch.Tensor,
    ) -> torch.Tensor:
        # The row's memory keys and values are projected once for its Q queries, not once per query
        # (they are the same tokens): the scores and the value sum are taken over the two key sets apart.
        R, Q, H = x.shape
        h, Km, W = self.num_heads, memory.shape[1], path.shape[1]
        dh = H // h
        q = self.q(self.norm_q(x)).reshape(R, Q, h, dh)
        k_mem, v_mem = self.kv(self.norm_m(memory)).reshape(R, Km, 2, h, dh).permute(2, 0, 3, 1, 4)  # [R, h, Km, dh]
        # A query's own W path keys are read by that query alone: rather than projecting each of them, the query
        # goes to the memory space, q . (W_k m_j + b_k) = (W_k^T q) . m_j + q . b_k, and the values are projected
        # after their weighted sum, sum_j w_j (W_v m_j + b_v) = W_v (sum_j w_j m_j) + (sum_j w_j) b_v: 2 products
        # of one row per query in place of W rows (8-11x fewer FLOPs at the demo and paper sizes).
        m_own = product_kernels.layer_norm(self.norm_m, path, self.cpu_kernels)  # [R * Q, W, Dm]
        q_rows = q.reshape(R * Q, h, dh)
        s_own = native_ops.bmm_nt(self.kv.query_pose(q_rows), m_own, self.kv.key_bias(q_rows),
                                  self.cpu_kernels)  # [R * Q, h, W]
        scores = torch.cat([torch.matmul(q.transpose(1, 2), k_mem.transpose(-1, -2)),  # [R, h, Q, Km]
                            s_own.reshape(R, Q, h, W).transpose(1, 2)], dim=-1).mul_(dh ** -0.5)  # [R, h, Q, Km + W]
        allowed = memory_attention_mask(torch.cat([memory_mask[:, None].expand(R, Q, Km), path_mask.reshape(R, Q, W)], -1))
        weights = scores.masked_fill_(~allowed[:, None], float("-inf")).softmax(-1)
        if self.training and self.dropout > 0:
            weights = F.dropout(weights, self.dropout)
        w_own = weights[..., Km:].transpose(1, 2).reshape(R * Q, h, W)
        own = self.kv.pose_value(torch.bmm(w_own, m_own), w_own.sum(-1, keepdim=True))  # [R * Q, h, dh]
        attn = torch.matmul(weights[..., :Km], v_mem).transpose(1, 2) + own.reshape(R, Q, h, dh)  # [R, Q, h, dh]
        x = x + self.out(attn.reshape(R, Q, H))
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

    def _memory(
        self, x_t: torch.Tensor, ctx: SceneContext
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """Keys of each target row: its memory [B*N, Km, D] and mask [B*N, Km], shared by its Q candidates;
        with path memory also each candidate's own [B*N*Q, W*k, D] and mask [B*N*Q, W*k] (else None)."""
        B, N, Q = x_t.shape[:3]
        memory, memory_mask = ctx.memory_rows()
        if self.path is None:
            return memory, memory_mask, None, None
        if ctx.pool is None or ctx.traj_std is None or ctx.pool.shape[2] == 0:
            raise ValueError("DisplacementField: path memory needs the encoder's pool (model.encoder.pool_size > 0) "
                             "and the trajectory normalisation in the context")
        traj_m = x_t * ctx.traj_std[:, :, None] + ctx.traj_mean[:, :, None]  # [B, N, Q, T, 2] metres
        path, path_mask = self.path(traj_m, ctx.pool, ctx.pool_pose, ctx.pool_mask)  # [B, N, Q, W*k, D]
        W = path.shape[3]
        return memory, memory_mask, path.reshape(B * N * Q, W, -1), path_mask.reshape(B * N * Q, W)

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
        memory, memory_mask, path, path_mask = self._memory(x_t, ctx)
        h = self.cond_in(feats).reshape(B * N, Q, -1)  # the Q queries of a target row
        for block in self.blocks:
            h = block(h, memory, memory_mask, path, path_mask)
        out = self.out(self.out_norm(h)).reshape(B, N, Q, T, 2)
        return self._displacement(out, x_t, t, start)
