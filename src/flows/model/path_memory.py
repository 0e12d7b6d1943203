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

from flows.model import product_kernels
from flows.model.local_attention import nearest_valid
from flows.model.relative_pose import RelativePoseEmbedding


class PathMemory(nn.Module):
    """Per-candidate memory of pool tokens near its waypoints -> ([..., W*k, D], mask [..., W*k])."""

    cpu_kernels: str = "native"  # native_kernels.CPU_KERNELS: the nearest-token search and the norm by C kernels or torch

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
        nearest-token search, equal distances in token order); gradients flow through the gathered
        features and the relative poses.
        """
        B, N, Q = traj_m.shape[:3]
        P, D = pool.shape[2], pool.shape[3]
        W, k = int(self.waypoint_steps.numel()), min(self.neighbors, P)
        wp = traj_m.index_select(3, self.waypoint_steps)  # [B, N, Q, W, 2]
        with torch.no_grad():
            # the search of the encoder's neighbourhoods: the C kernel on CPU, no [.., W, P] distance tensors
            idx, valid = nearest_valid(wp.reshape(B * N, Q * W, 2), pool_pose[..., :2].reshape(B * N, P, 2),
                                       pool_mask.reshape(B * N, P), k, self.cpu_kernels)  # [B * N, Q * W, k]
            flat = (idx + (torch.arange(B * N, device=pool.device) * P)[:, None, None]).reshape(-1)  # rows of [B*N*P]
            valid = valid.reshape(B, N, Q, W * k)
        # whole rows by index_select (~5x faster on CPU than the same gather by advanced indexing)
        feats = pool.reshape(B * N * P, D).index_select(0, flat).reshape(B, N, Q, W, k, D)
        tok = pool_pose.reshape(B * N * P, -1).index_select(0, flat).reshape(B, N, Q, W, k, -1)  # [..., 5]
        dxy = tok[..., :2] - wp[:, :, :, :, None, :]  # token relative to the waypoint, target-frame axes
        rel = torch.cat([dxy, tok[..., 2:4], dxy.norm(dim=-1, keepdim=True)], dim=-1)  # [B, N, Q, W, k, 5]
        # called with a batch-leading index (not .weight) so stacked ensemble leaves apply per member
        wp_index = torch.arange(W, device=pool.device).expand(B, W)  # [B, W]
        wp_emb = self.waypoint_embedding(wp_index)[:, None, None, :, None, :]  # [B, 1, 1, W, 1, D]
        # feats + pose(rel), the sum fused into the pose MLP's last product (a fresh tensor: the in-place add is safe)
        mem = product_kernels.layer_norm(self.norm, self.pose(rel, add=feats).add_(wp_emb),
                                        self.cpu_kernels).reshape(B, N, Q, W * k, D)
        keep = valid[..., None].to(mem.dtype)
        # in place without autograd only: with it, a norm other than nn.LayerNorm (a stacked ensemble's) may keep its output
        return (mem * keep if torch.is_grad_enabled() else mem.mul_(keep)), valid
