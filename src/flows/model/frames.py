"""Frame changes of predictions: target frame -> scene frame -> global frame (float64)."""

from __future__ import annotations

import torch


def gather_target_pose(agent_pose: torch.Tensor, target_index: torch.Tensor) -> torch.Tensor:
    """agent_pose [B, A, 3], target_index [B, N] -> target pose in the scene frame [B, N, 3]."""
    return torch.gather(agent_pose, 1, target_index[..., None].expand(-1, -1, agent_pose.shape[-1]))


def _rotate(xy: torch.Tensor, heading: torch.Tensor) -> torch.Tensor:
    c, s = torch.cos(heading)[..., None], torch.sin(heading)[..., None]
    x, y = xy[..., :1], xy[..., 1:]
    return torch.cat([c * x - s * y, s * x + c * y], dim=-1)


def target_to_scene(traj: torch.Tensor, target_pose: torch.Tensor) -> torch.Tensor:
    """traj [B, N, ..., T, 2] in each target's frame, target_pose [B, N, 3] -> scene frame, float64."""
    extra = traj.ndim - target_pose.ndim - 1
    pose = target_pose.double().reshape(target_pose.shape[:2] + (1,) * extra + (3,))
    return _rotate(traj.double(), pose[..., None, 2]) + pose[..., None, :2]


def target_to_global(traj: torch.Tensor, agent_pose: torch.Tensor, origin: torch.Tensor) -> torch.Tensor:
    """traj [B, N, ..., T, 2] target frame, agent_pose [B, N, 3] (target poses, scene frame), origin [B, 3] -> float64 global xy."""
    scene = target_to_scene(traj, agent_pose)
    o = origin.double().reshape(origin.shape[:1] + (1,) * (scene.ndim - 2) + (3,))
    return _rotate(scene, o[..., 2]) + o[..., :2]


def global_prediction_rows(batch: dict, out: dict) -> dict:
    """One row per valid target of `predict` output: scenario_id, object_id [R], trajectory [R, K, T, 2] f64 global, score [R, K]."""
    pose = gather_target_pose(batch["agent_pose"], batch["target_index"])
    traj = target_to_global(out["trajectory"], pose, batch["origin"])  # [B, N, K, T, 2]
    mask = batch["target_mask"]
    b_idx = mask.nonzero()[:, 0].tolist()
    return {
        "scenario_id": [batch["scenario_id"][b] for b in b_idx],
        "object_id": batch["target_ids"][mask].long(),
        "trajectory": traj[mask],
        "score": out["score"][mask],
    }


def predictions_in_scene_frame(outputs: dict, batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """The valid targets' modes in the scene frame, in the (scene, target) order of `from_batch`.

    outputs: `trajectory` [B, N, K, T, 2] target frame, `score` [B, N, K].
    Returns trajectory [R, K, T, 2] float64 scene frame and score [R, K].
    """
    pose = gather_target_pose(batch["agent_pose"], batch["target_index"])  # [B, N, 3]
    scene = target_to_scene(outputs["trajectory"], pose)  # [B, N, K, T, 2]
    mask = batch["target_mask"].bool()
    return scene[mask], outputs["score"][mask]
