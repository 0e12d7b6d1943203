"""Relative pose of one token seen from another token's frame, and its learned embedding."""

from __future__ import annotations

import torch
from torch import nn

from flows.model.linear import Linear, linear_add, linear_relu

RELATIVE_POSE_DIM = 5  # dx, dy, cos dθ, sin dθ, distance


def relative_pose(query_pose: torch.Tensor, key_pose: torch.Tensor) -> torch.Tensor:
    """Pose of `key_pose` in the frame of `query_pose`: (dx, dy, cos dθ, sin dθ, distance).

    Both are (x, y, heading) broadcastable to a common shape [..., 3]; the result is [..., 5].
    Only differences of poses enter, so the result is invariant to a rigid transform of both.
    """
    dxy = key_pose[..., :2] - query_pose[..., :2]  # [..., 2] scene frame
    cos_q = torch.cos(query_pose[..., 2])
    sin_q = torch.sin(query_pose[..., 2])
    # Rotate by -heading of the query: x along the query's heading, y to its left.
    dx = cos_q * dxy[..., 0] + sin_q * dxy[..., 1]
    dy = -sin_q * dxy[..., 0] + cos_q * dxy[..., 1]
    dtheta = key_pose[..., 2] - query_pose[..., 2]
    distance = torch.sqrt(dx * dx + dy * dy)
    return torch.stack([dx, dy, torch.cos(dtheta), torch.sin(dtheta), distance], dim=-1)


class RelativePoseEmbedding(nn.Module):
    """MLP from relative pose features [..., 5] to [..., out_dim].

    Distances are scaled by `distance_scale` (metres) before the MLP so that inputs stay O(1)
    over the tens of metres a neighbourhood spans.
    """

    def __init__(self, out_dim: int, hidden_dim: int, distance_scale: float = 10.0) -> None:
        super().__init__()
        self.distance_scale = float(distance_scale)
        self.mlp = nn.Sequential(
            Linear(RELATIVE_POSE_DIM, hidden_dim),
            nn.ReLU(),
            Linear(hidden_dim, hidden_dim),
            nn.ReLU(),
            Linear(hidden_dim, out_dim),
        )

    def forward(self, rel: torch.Tensor, relu: bool = False, add: torch.Tensor | None = None) -> torch.Tensor:
        """Embed relative poses [..., 5] -> [..., out_dim] (relu: its ReLU; add [..., out_dim]: add + the embedding;
        either fused into the last product)."""
        scale = rel.new_tensor([self.distance_scale, self.distance_scale, 1.0, 1.0, self.distance_scale])
        x = (rel / scale).to(self.mlp[0].weight.dtype)
        first, _, mid, _, last = self.mlp  # Linear, ReLU, Linear, ReLU, Linear
        x = linear_relu(mid, linear_relu(first, x))
        if add is not None:
            if relu:
                raise ValueError("RelativePoseEmbedding: relu and add are separate post-ops, pass one")
            return linear_add(last, x, add)
        return linear_relu(last, x) if relu else last(x)
