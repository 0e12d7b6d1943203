"""Per-agent official metric quantities, vectorised over agents (the inputs of every pool)."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from flows.metrics import config as C
from flows.metrics.displacement import mode_errors, speed_scale_factor
from flows.metrics.ground_truth import TargetGroundTruth
from flows.metrics.overlap import overlap_per_point, top_mode_index
from flows.metrics.trajectory_type import classify_trajectory, map_bucket

# Agents per overlap chunk: bounds the [chunk, A, 16, 5] gather of the other objects' boxes.
OVERLAP_CHUNK = 1024


@dataclass
class AgentStats:
    """Official per-agent quantities at the measurement steps 5, 9, 15 (NaN = no measurement)."""

    object_type: torch.Tensor  # [R] WOMD code
    speed: torch.Tensor  # [R] |v| at the current step
    speed_scale: torch.Tensor  # [R]
    lateral_threshold: torch.Tensor  # [R, 3] scaled thresholds
    longitudinal_threshold: torch.Tensor  # [R, 3]
    trajectory_type: torch.Tensor  # [R] -1 = no type
    bucket: torch.Tensor  # [R] mAP bucket (RIGHT_U_TURN merged), -1 = none
    min_ade: torch.Tensor  # [R, 3]
    min_fde: torch.Tensor  # [R, 3]
    miss: torch.Tensor  # [R, 3] 0/1
    overlap: torch.Tensor  # [R, 3] 0/1, always measured
    sample_score: torch.Tensor  # [R, 3, K6] raw confidences of the first <=6 modes, sorted descending
    sample_tp: torch.Tensor  # [R, 3, K6] bool: the first matching mode in confidence order
    sample_duplicate: torch.Tensor  # [R, 3, K6] bool: a later matching mode (dropped by soft mAP)
    sample_valid: torch.Tensor  # [R, 3, K6] bool: the sample enters the mAP pool
    errors_lateral: torch.Tensor  # [R, K6, 3] in the given mode order
    errors_longitudinal: torch.Tensor  # [R, K6, 3]
    is_match: torch.Tensor  # [R, K6, 3]


def to_two_hz(trajectory: torch.Tensor) -> torch.Tensor:
    """[R, K, 80 or 16, 2] -> [R, K, 16, 2]: keep elements 4, 9, ..., 79 of a 10 Hz path."""
    steps = trajectory.shape[-2]
    if steps == C.NUM_PREDICTION_POINTS:
        return trajectory
    if steps == C.NUM_FUTURE_STEPS:
        return trajectory[..., C.STEPS_PER_POINT - 1 :: C.STEPS_PER_POINT, :]
    raise ValueError(f"trajectory must have 80 (10 Hz) or 16 (2 Hz) steps, got shape {tuple(trajectory.shape)}")


def compute_agent_stats(trajectory: torch.Tensor, score: torch.Tensor, gt: TargetGroundTruth) -> AgentStats:
    """All official per-agent quantities for predictions in the GT's frame.

    trajectory: [R, K, 80 or 16, 2]; score: [R, K] raw confidences (K >= 1; only the first 6 modes
    count, the normalising sum of the overlap mode uses all K).
    """
    if trajectory.ndim != 4 or trajectory.shape[-1] != 2 or trajectory.shape[1] < 1:
        raise ValueError(f"trajectory must be [R, K>=1, T, 2], got {tuple(trajectory.shape)}")
    if score.shape != trajectory.shape[:2]:
        raise ValueError(f"score must be {tuple(trajectory.shape[:2])}, got {tuple(score.shape)}")
    dtype = torch.float64
    path = to_two_hz(trajectory).to(dtype)
    score = score.to(dtype)
    first = path[:, : C.MAX_PREDICTIONS]
    first_score = score[:, : C.MAX_PREDICTIONS]
    states = gt.states.to(dtype)
    point_index = [C.STEPS_PER_POINT * (i + 1) for i in range(C.NUM_PREDICTION_POINTS)]
    gt_xy = states[:, point_index, :2]
    gt_heading = states[:, point_index, 2]
    gt_valid = gt.valid[:, point_index]

    speed = torch.hypot(states[:, 0, 3], states[:, 0, 4])
    scale = speed_scale_factor(speed)
    errors = mode_errors(first, gt_xy, gt_heading, gt_valid, scale)
    nan = torch.full_like(errors.fde[:, 0], float("nan"))
    min_ade = torch.nan_to_num(errors.ade, nan=float("inf")).amin(dim=1)
    min_ade = torch.where(torch.isinf(min_ade), nan, min_ade)
    min_fde = torch.nan_to_num(errors.fde, nan=float("inf")).amin(dim=1)
    min_fde = torch.where(torch.isinf(min_fde), nan, min_fde)
    miss = torch.where(errors.gt_valid_at_step, (~errors.is_match.any(dim=1)).to(dtype), nan)

    trajectory_type = classify_trajectory(states, gt.valid)
    bucket = map_bucket(trajectory_type)
    order = torch.argsort(first_score, dim=1, descending=True, stable=True)  # [R, K6]
    sorted_score = torch.gather(first_score, 1, order)
    match_sorted = torch.gather(errors.is_match, 1, order[..., None].expand_as(errors.is_match))
    match_sorted = match_sorted.permute(0, 2, 1)  # [R, 3, K6]
    before = torch.cumsum(match_sorted.to(torch.int32), dim=-1) - match_sorted.to(torch.int32)
    tp = match_sorted & (before == 0)
    duplicate = match_sorted & (before > 0)
    sample_valid = (errors.gt_valid_at_step & (bucket >= 0)[:, None])[..., None].expand_as(tp)

    overlap_points = torch.zeros(path.shape[0], C.NUM_PREDICTION_POINTS, dtype=torch.bool, device=path.device)
    top = top_mode_index(score)
    top_path = path[torch.arange(path.shape[0], device=path.device), top.clamp(max=path.shape[1] - 1)]
    # A zero-padded top index beyond K cannot win the arg-max (the normalised vector sums to 1).
    for lo in range(0, path.shape[0], OVERLAP_CHUNK):
        hi = min(lo + OVERLAP_CHUNK, path.shape[0])
        overlap_points[lo:hi] = overlap_per_point(
            top_path[lo:hi], gt.size[lo:hi].to(dtype), gt.boxes, gt.box_valid, gt.scene_index[lo:hi], gt.row[lo:hi]
        )
    overlap = torch.cummax(overlap_points.to(torch.int8), dim=1).values[:, list(C.MEASUREMENT_STEPS)].to(dtype)

    lat_thr = torch.tensor(C.LATERAL_MISS_THRESHOLDS, dtype=dtype, device=path.device)
    lon_thr = torch.tensor(C.LONGITUDINAL_MISS_THRESHOLDS, dtype=dtype, device=path.device)
    return AgentStats(
        object_type=gt.object_type,
        speed=speed,
        speed_scale=scale,
        lateral_threshold=scale[:, None] * lat_thr,
        longitudinal_threshold=scale[:, None] * lon_thr,
        trajectory_type=trajectory_type,
        bucket=bucket,
        min_ade=min_ade,
        min_fde=min_fde,
        miss=miss,
        overlap=overlap,
        sample_score=sorted_score[:, None, :].expand(-1, len(C.MEASUREMENT_STEPS), -1),
        sample_tp=tp,
        sample_duplicate=duplicate,
        sample_valid=sample_valid,
        errors_lateral=errors.lateral,
        errors_longitudinal=errors.longitudinal,
        is_match=errors.is_match,
    )
