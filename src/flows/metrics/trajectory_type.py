"""ClassifyTrack (2024 thresholds) and the mAP bucket with RIGHT_U_TURN merged into RIGHT_TURN."""

from __future__ import annotations

import math

import torch

from flows.metrics import config as C


def wrap_angle(angle: torch.Tensor) -> torch.Tensor:
    """Wrap angles to [-pi, pi)."""
    return torch.remainder(angle + math.pi, 2.0 * math.pi) - math.pi


def classify_trajectory(states: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Trajectory type of each agent from its GT (official `ClassifyTrack`); -1 where it has no type.

    states: [R, 81, 5] x, y, heading, vx, vy at track steps 10..90; valid: [R, 81].
    Returns [R] int64 codes of `config.TRAJECTORY_TYPE_NAMES`.
    """
    num = states.shape[0]
    future_valid = valid[:, 1:]  # [R, 80] steps 11..90
    steps = torch.arange(future_valid.shape[1], device=states.device)
    last = torch.where(future_valid, steps, -1).amax(dim=1) if num else steps[:0]
    has_type = valid[:, 0] & (last >= 0)
    start = states[:, 0]
    end = states[torch.arange(num, device=states.device), last.clamp(min=0) + 1]
    delta = end[:, :2] - start[:, :2]
    displacement = torch.linalg.vector_norm(delta, dim=-1)
    cos_h, sin_h = torch.cos(start[:, 2]), torch.sin(start[:, 2])
    dx = cos_h * delta[:, 0] + sin_h * delta[:, 1]
    dy = -sin_h * delta[:, 0] + cos_h * delta[:, 1]
    heading_diff = wrap_angle(end[:, 2] - start[:, 2])
    max_speed = torch.maximum(torch.hypot(start[:, 3], start[:, 4]), torch.hypot(end[:, 3], end[:, 4]))

    turn_right = torch.where(dx < C.U_TURN_MAX_LONGITUDINAL, C.RIGHT_U_TURN, C.RIGHT_TURN)
    turn_left = torch.where(dx < C.U_TURN_MAX_LONGITUDINAL, C.LEFT_U_TURN, C.LEFT_TURN)
    turning = torch.where(dy < 0, turn_right, turn_left)
    straight = torch.where(
        dy.abs() < C.STRAIGHT_MAX_LATERAL,
        torch.full_like(turning, C.STRAIGHT),
        torch.where(dy < 0, C.STRAIGHT_RIGHT, C.STRAIGHT_LEFT),
    )
    moving = torch.where(heading_diff.abs() < C.STRAIGHT_MAX_ABS_HEADING_DIFF, straight, turning)
    stationary = (max_speed < C.STATIONARY_MAX_SPEED) & (displacement < C.STATIONARY_MAX_DISPLACEMENT)
    kind = torch.where(stationary, torch.full_like(moving, C.STATIONARY), moving)
    return torch.where(has_type, kind, torch.full_like(kind, -1)).to(torch.int64)


def map_bucket(trajectory_type: torch.Tensor) -> torch.Tensor:
    """mAP bucket of each trajectory type: RIGHT_U_TURN counts as RIGHT_TURN; -1 stays -1."""
    return torch.where(trajectory_type == C.RIGHT_U_TURN, C.RIGHT_TURN, trajectory_type)
