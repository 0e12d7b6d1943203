"""Path memory: the scene tokens nearest to waypoints of each candidate trajectory.

The target's own memory holds the tokens nearest to where the agent is now; an anchor 80 m down a
lane needs the lanes it passes. As MTR's decoder gathers the map polylines near each query's
predicted trajectory, the displacement field gathers, for every candidate, the `neighbors` pool
tokens nearest to each of a few waypoints of the candidate (in metres, the target's frame) and
attends over them with their pose relative to that waypoint.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from flows.model.relative_pose import RelativePoseEmbedding


class PathMemory(nn.Module):
    """Per-candidate memory of pool tokens near its waypoints -> ([..., W*k, D], mask [..., W*k])."""

    def __init__(self, context_dim: int, waypoint_steps: Sequence[int], neighbors: int, pose_hidden_dim: int = 64) -> None:
        super().__init__()
        if neighbors < 1 or not waypoint_steps:
            raise ValueError(f"PathMemory: need neighbors >= 1 and waypoint steps, got {neighbors}, {list(waypoint_steps)}")
        self.neighbors = int(neighbors)
        self.register_buffer("waypoint_steps", torch.tensor(list(waypoint_steps), dtype=torch.long), persistent=False)
        self.pose = RelativePoseEmbedding(context_dim, pose_hidden_dim)
        self.waypoint_embedding = nn.Embedding(len(waypoint_steps), context_dim)
        self.norm = nn.LayerNorm(context_dim)

    @property
    def size(self) -> int:
        """Tokens per candidate: waypoints x neighbours."""
        return int(self.waypoint_steps.numel()) * self.neighbors

    def forward(
        self, traj_m: torch.Tensor, pool: torch.Tensor, pool_pose: torch.Tensor, pool_mask: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """traj_m [B, N, Q, T, 2] metres (target frame); pool [B, N, P, D]; pool_pose [B, N, P, 5] (target frame); pool_mask [B, N, P].

        -> memory [B, N, Q, W*k, D], mask [B, N, Q, W*k]. Indices are chosen without gradient (a
        nearest-token search); gradients flow through the gathered features and the relative poses.
        """
        B, N, Q = traj_m.shape[:3]
        P, D = pool.shape[2], pool.shape[3]
        W, k = int(self.waypoint_steps.numel()), min(self.neighbors, P)
        wp = traj_m.index_select(3, self.waypoint_steps)  # [B, N, Q, W, 2]
        pxy = pool_pose[..., :2]  # [B, N, P, 2]
        with torch.no_grad():
            # x and y apart: the same sums as .square().sum(-1), without a reduction over a size-2 axis (~10x slower)
            dx = wp[:, :, :, :, None, 0] - pxy[:, :, None, None, :, 0]  # [B, N, Q, W, P]
            dy = wp[:, :, :, :, None, 1] - pxy[:, :, None, None, :, 1]
            d2 = dx * dx + dy * dy
            d2 = d2.masked_fill(~pool_mask[:, :, None, None], float("inf"))
            dist2, idx = d2.topk(k, dim=-1, largest=False)  # [B, N, Q, W, k]
            valid = torch.isfinite(dist2).reshape(B, N, Q, W * k)
        rows = torch.arange(B * N, device=pool.device)[:, None]  # [B*N, 1]
        flat = idx.reshape(B * N, Q * W * k)
        feats = pool.reshape(B * N, P, D)[rows, flat].reshape(B, N, Q, W, k, D)
        tok = pool_pose.reshape(B * N, P, -1)[rows, flat].reshape(B, N, Q, W, k, -1)  # [..., 5]
        dxy = tok[..., :2] - wp[:, :, :, :, None, :]  # token relative to the waypoint, target-frame axes
        rel = torch.cat([dxy, tok[..., 2:4], dxy.norm(dim=-1, keepdim=True)], dim=-1)  # [B, N, Q, W, k, 5]
        # called with a batch-leading index (not .weight) so stacked ensemble leaves apply per member
        wp_index = torch.arange(W, device=pool.device).expand(B, W)  # [B, W]
        wp_emb = self.waypoint_embedding(wp_index)[:, None, None, :, None, :]  # [B, 1, 1, W, 1, D]
        mem = self.norm(feats + self.pose(rel) + wp_emb).reshape(B, N, Q, W * k, D)
        return mem * valid[..., None].to(mem.dtype), valid
