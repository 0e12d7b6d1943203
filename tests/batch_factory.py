"""Random batches in the collate format of docs/contracts.md section 4, for model-level tests."""

from __future__ import annotations

import math

import torch

from flows.data.features import AGENT_FEATURE_DIM, MAP_FEATURE_DIM


def random_batch(
    batch_size: int = 2,
    num_agents: int = 12,
    num_map: int = 20,
    num_points: int = 20,
    num_targets: int = 3,
    future_steps: int = 80,
    seed: int = 0,
) -> dict:
    """A batch whose masks, poses and futures are plausible but random (not a real scene)."""
    g = torch.Generator().manual_seed(seed)
    B, A, M, P, N, T = batch_size, num_agents, num_map, num_points, num_targets, future_steps
    agent_pose = torch.cat([torch.randn(B, A, 2, generator=g) * 20, (torch.rand(B, A, 1, generator=g) * 2 - 1) * math.pi], -1)
    map_pose = torch.cat([torch.randn(B, M, 2, generator=g) * 25, (torch.rand(B, M, 1, generator=g) * 2 - 1) * math.pi], -1)
    agent_mask = torch.ones(B, A, dtype=torch.bool)
    agent_mask[1:, A - 3 :] = False
    map_mask = torch.ones(B, M, dtype=torch.bool)
    map_mask[1:, M - 4 :] = False
    agent_valid = torch.rand(B, A, 11, generator=g) > 0.1
    agent_valid[..., -1] = True
    agent_valid &= agent_mask[..., None]
    map_point_valid = (torch.rand(B, M, P, generator=g) > 0.1) & map_mask[..., None]
    agent_features = torch.randn(B, A, 11, AGENT_FEATURE_DIM, generator=g) * agent_valid[..., None]
    map_features = torch.randn(B, M, P, MAP_FEATURE_DIM, generator=g) * map_point_valid[..., None]
    target_index = torch.stack([torch.randperm(A - 3, generator=g)[:N] for _ in range(B)])
    target_mask = torch.ones(B, N, dtype=torch.bool)
    target_mask[1:, N - 1 :] = False
    steps = torch.arange(1, T + 1, dtype=torch.float32) / 10.0
    speed = torch.rand(B, N, 1, generator=g) * 12
    curve = torch.randn(B, N, 1, generator=g) * 0.02
    x = speed * steps
    y = curve * x**2
    target_future = torch.stack([x, y], -1) * target_mask[..., None, None]
    target_future_valid = (torch.rand(B, N, T, generator=g) > 0.05) & target_mask[..., None]
    return {
        "agent_pose": agent_pose * agent_mask[..., None],
        "agent_features": agent_features,
        "agent_valid": agent_valid,
        "agent_mask": agent_mask,
        "agent_type": torch.randint(1, 4, (B, A), generator=g) * agent_mask,
        "map_pose": map_pose * map_mask[..., None],
        "map_features": map_features,
        "map_point_valid": map_point_valid,
        "map_mask": map_mask,
        "map_type": torch.randint(0, 21, (B, M), generator=g) * map_mask,
        "target_index": target_index,
        "target_mask": target_mask,
        "target_type": torch.randint(1, 4, (B, N), generator=g) * target_mask,
        "target_future": target_future,
        "target_future_valid": target_future_valid,
        "origin": torch.randn(B, 3, dtype=torch.float64) * 1000,
        "target_ids": torch.arange(B * N).reshape(B, N),
        "scenario_id": [f"scene{i}" for i in range(B)],
    }
