"""The weight-free part of scene encoding: token poses, k-nearest neighbours and relative poses.

It depends only on the batch and the two neighbourhood sizes, never on learned weights, so the
models that see one batch (ensemble members, a student and its EMA teacher) compute it once and
share it.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch

from flows.model import native_kernels
from flows.model.local_attention import gather_tokens, nearest_valid
from flows.model.relative_pose import relative_pose


@dataclass
class SceneGeometry:
    """Where every token is and which tokens each token and each target attends to."""

    token_pose: torch.Tensor  # [B, L, 3] scene frame (agents then map segments)
    token_mask: torch.Tensor  # [B, L]
    nbr_index: torch.Tensor  # [B, L, k] into the token axis
    nbr_valid: torch.Tensor  # [B, L, k]
    nbr_rel_pose: torch.Tensor  # [B, L, k, 5] neighbour pose in the token's frame
    target_index: torch.Tensor  # [B, N] into the token axis (0 for padded targets)
    target_pose: torch.Tensor  # [B, N, 3]
    mem_index: torch.Tensor  # [B, N, Km] into the token axis
    mem_valid: torch.Tensor  # [B, N, Km] (False for padded targets)
    mem_rel_pose: torch.Tensor  # [B, N, Km, 5] memory token pose in the target's frame
    # The displacement field's path pool (flows.model.path_memory): P tokens nearest to a point
    # `pool_ahead` metres ahead of each target; P = 0 when the field gathers no path memory.
    pool_index: torch.Tensor  # [B, N, P] into the token axis
    pool_valid: torch.Tensor  # [B, N, P]
    pool_rel_pose: torch.Tensor  # [B, N, P, 5] pool token pose in the target's frame

    def select_scenes(self, scenes: torch.Tensor) -> SceneGeometry:
        """The geometry of the sub-batch of the given scene rows (every field is per scene)."""
        return SceneGeometry(**{f.name: getattr(self, f.name).index_select(0, scenes) for f in fields(self)})

    @property
    def num_neighbors(self) -> int:
        """k of the token neighbourhoods."""
        return int(self.nbr_index.shape[-1])

    @property
    def memory_size(self) -> int:
        """Km of the target memories."""
        return int(self.mem_index.shape[-1])

    @property
    def pool_size(self) -> int:
        """P of the path pools."""
        return int(self.pool_index.shape[-1])


def gathered_relative_pose(pose: torch.Tensor, query: torch.Tensor, index: torch.Tensor,
                           cpu_kernels: str = "native") -> torch.Tensor:
    """The poses of tokens index [B, Lq, k] of pose [B, L, 3] in the frames of query [B, Lq, 3] -> [B, Lq, k, 5].

    relative_pose(query[:, :, None], gather_tokens(pose, index)); "native" runs the gather and the arithmetic in one
    C pass where it applies (native_kernels.relative_pose_gather, the same bits), not the eight [B, Lq, k] tensors of
    the torch ops and their stack.
    """
    if (cpu_kernels == "native" and index.device.type == "cpu" and native_kernels.applies(pose, query)
            and not (torch.is_grad_enabled() and (pose.requires_grad or query.requires_grad))):
        return native_kernels.relative_pose_gather(pose, query, index)
    return relative_pose(query[:, :, None, :], gather_tokens(pose, index))


def scene_geometry(
    batch: dict, num_neighbors: int, memory_size: int, pool_size: int = 0, pool_ahead: float = 0.0,
    cpu_kernels: str = "native",
) -> SceneGeometry:
    """Geometry of a collated batch (docs/contracts.md §4): neighbourhoods of k = num_neighbors, Km = memory_size, path pools of P = pool_size.

    `cpu_kernels` picks the neighbour search and the relative poses' kernels on CPU (local_attention.nearest_valid,
    gathered_relative_pose).
    """
    token_mask = torch.cat([batch["agent_mask"], batch["map_mask"]], dim=1)  # [B, L]
    token_pose = torch.cat([batch["agent_pose"], batch["map_pose"]], dim=1)  # [B, L, 3]
    nbr_index, nbr_valid = nearest_valid(token_pose[..., :2], token_pose[..., :2], token_mask, num_neighbors, cpu_kernels)
    nbr_rel_pose = gathered_relative_pose(token_pose, token_pose, nbr_index, cpu_kernels)  # [B, L, k, 5]

    target_mask = batch["target_mask"]  # [B, N]
    target_index = batch["target_index"].masked_fill(~target_mask, 0)  # [B, N]
    target_pose = gather_tokens(token_pose, target_index[..., None])[:, :, 0]  # [B, N, 3]
    mem_index, mem_valid = nearest_valid(target_pose[..., :2], token_pose[..., :2], token_mask, memory_size, cpu_kernels)
    mem_valid = mem_valid & target_mask[..., None]  # [B, N, Km]
    mem_rel_pose = gathered_relative_pose(token_pose, target_pose, mem_index, cpu_kernels)  # [B, N, Km, 5]
    if pool_size > 0:
        heading = target_pose[..., 2]
        ahead = target_pose[..., :2] + pool_ahead * torch.stack([torch.cos(heading), torch.sin(heading)], dim=-1)
        pool_index, pool_valid = nearest_valid(ahead, token_pose[..., :2], token_mask, pool_size, cpu_kernels)
        pool_valid = pool_valid & target_mask[..., None]  # [B, N, P]
        pool_rel_pose = gathered_relative_pose(token_pose, target_pose, pool_index, cpu_kernels)  # [B, N, P, 5]
    else:
        B, N = target_mask.shape
        pool_index = target_index.new_zeros(B, N, 0)
        pool_valid = target_mask.new_zeros(B, N, 0)
        pool_rel_pose = token_pose.new_zeros(B, N, 0, 5)
    return SceneGeometry(
        token_pose=token_pose,
        token_mask=token_mask,
        nbr_index=nbr_index,
        nbr_valid=nbr_valid,
        nbr_rel_pose=nbr_rel_pose,
        target_index=target_index,
        target_pose=target_pose,
        mem_index=mem_index,
        mem_valid=mem_valid,
        mem_rel_pose=mem_rel_pose,
        pool_index=pool_index,
        pool_valid=pool_valid,
        pool_rel_pose=pool_rel_pose,
    )
