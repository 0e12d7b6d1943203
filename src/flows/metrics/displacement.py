"""Per-mode displacement errors, speed-scaled lateral/longitudinal matching (official IsMatch)."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from flows.metrics import config as C


def speed_scale_factor(speed: torch.Tensor) -> torch.Tensor:
    """Official `SpeedScaleFactor`: 0.5 below 1.4 m/s, 1.0 above 11 m/s, linear in between."""
    fraction = (speed - C.SPEED_LOWER_BOUND) / (C.SPEED_UPPER_BOUND - C.SPEED_LOWER_BOUND)
    between = C.SPEED_SCALE_LOWER + (C.SPEED_SCALE_UPPER - C.SPEED_SCALE_LOWER) * fraction
    scale = torch.where(speed < C.SPEED_LOWER_BOUND, torch.full_like(speed, C.SPEED_SCALE_LOWER), between)
    return torch.where(speed > C.SPEED_UPPER_BOUND, torch.full_like(speed, C.SPEED_SCALE_UPPER), scale)


@dataclass
class ModeErrors:
    """Per-mode errors at the three measurement steps (NaN where undefined)."""

    ade: torch.Tensor  # [R, K, 3] mean distance over valid points 0..s
    fde: torch.Tensor  # [R, K, 3] distance at point s
    longitudinal: torch.Tensor  # [R, K, 3] error along the GT heading at s (unscaled)
    lateral: torch.Tensor  # [R, K, 3] error to the left of the GT heading at s (unscaled)
    is_match: torch.Tensor  # [R, K, 3] bool, False where GT is invalid at s
    gt_valid_at_step: torch.Tensor  # [R, 3] bool


def mode_errors(
    trajectory: torch.Tensor,  # [R, K, 16, 2] 2 Hz points, same frame as the GT
    gt_xy: torch.Tensor,  # [R, 16, 2]
    gt_heading: torch.Tensor,  # [R, 16]
    gt_valid: torch.Tensor,  # [R, 16] bool
    scale: torch.Tensor,  # [R] speed scale factor
) -> ModeErrors:
    """ADE/FDE and the official match test of every mode at the measurement steps 5, 9, 15."""
    steps = list(C.MEASUREMENT_STEPS)
    dist = torch.linalg.vector_norm(trajectory - gt_xy[:, None], dim=-1)  # [R, K, 16]
    valid = gt_valid[:, None, :].to(dist.dtype)
    cum_sum = torch.cumsum(torch.where(gt_valid[:, None, :], dist, 0.0), dim=-1)[..., steps]
    cum_count = torch.cumsum(valid, dim=-1)[..., steps].expand_as(cum_sum)
    nan = torch.full_like(cum_sum, float("nan"))
    ade = torch.where(cum_count > 0, cum_sum / cum_count.clamp(min=1), nan)
    gt_valid_at_step = gt_valid[:, steps]  # [R, 3]
    fde = torch.where(gt_valid_at_step[:, None, :], dist[..., steps], nan)

    error = trajectory[:, :, steps] - gt_xy[:, None, steps]  # [R, K, 3, 2]
    heading = gt_heading[:, None, steps]  # [R, 1, 3]
    cos_h, sin_h = torch.cos(heading), torch.sin(heading)
    longitudinal = cos_h * error[..., 0] + sin_h * error[..., 1]
    lateral = -sin_h * error[..., 0] + cos_h * error[..., 1]
    lat_thr = torch.tensor(C.LATERAL_MISS_THRESHOLDS, dtype=dist.dtype, device=dist.device)
    lon_thr = torch.tensor(C.LONGITUDINAL_MISS_THRESHOLDS, dtype=dist.dtype, device=dist.device)
    # The official code divides the errors by the scale (not the thresholds by its inverse).
    s = scale[:, None, None]
    is_match = ((lateral / s).abs() <= lat_thr) & ((longitudinal / s).abs() <= lon_thr)
    is_match &= gt_valid_at_step[:, None, :]
    return ModeErrors(ade, fde, longitudinal, lateral, is_match, gt_valid_at_step)
