"""Hand-made metric ground truth: agents on straight lines in one scene, for rule-by-rule tests."""

from __future__ import annotations

import math

import torch

from flows.metrics.ground_truth import TargetGroundTruth

POINTS = [5 * (i + 1) for i in range(16)]  # rows of `states` at the 2 Hz points


def straight_gt(speeds, headings=None, types=None, length=4.5, width=2.0, extra_boxes=None) -> TargetGroundTruth:
    """R agents driving straight from (0, 10 * i) at `speeds`; their own boxes are the scene's rows 0..R-1.

    extra_boxes: optional [E, 16, 5] (x, y, length, width, heading) boxes of other objects, all valid.
    """
    speeds = torch.as_tensor(speeds, dtype=torch.float64)
    num = len(speeds)
    headings = torch.zeros(num, dtype=torch.float64) if headings is None else torch.as_tensor(headings).double()
    types = torch.ones(num, dtype=torch.int64) if types is None else torch.as_tensor(types, dtype=torch.int64)
    t = torch.arange(81, dtype=torch.float64) / 10.0
    cos_h, sin_h = torch.cos(headings)[:, None], torch.sin(headings)[:, None]
    states = torch.stack(
        [
            speeds[:, None] * t * cos_h,
            speeds[:, None] * t * sin_h + 10.0 * torch.arange(num, dtype=torch.float64)[:, None],
            headings[:, None].expand(-1, 81),
            (speeds[:, None] * cos_h).expand(-1, 81),
            (speeds[:, None] * sin_h).expand(-1, 81),
        ],
        dim=-1,
    )
    own = torch.cat(
        [states[:, POINTS, :2], torch.full((num, 16, 1), length), torch.full((num, 16, 1), width),
         states[:, POINTS, 2:3]],
        dim=-1,
    )
    boxes = own if extra_boxes is None else torch.cat([own, torch.as_tensor(extra_boxes).double()], dim=0)
    return TargetGroundTruth(
        object_type=types,
        states=states,
        valid=torch.ones(num, 81, dtype=torch.bool),
        size=own[..., 2:4].clone(),
        boxes=boxes[None],
        box_valid=torch.ones(1, boxes.shape[0], 16, dtype=torch.bool),
        scene_index=torch.zeros(num, dtype=torch.int64),
        row=torch.arange(num),
        scenario_ids=["hand_made"],
        object_id=torch.arange(num),
    )


def gt_paths(gt: TargetGroundTruth, num_modes: int) -> torch.Tensor:
    """[R, K, 16, 2]: every mode equal to the GT at the 2 Hz points."""
    return gt.states[:, POINTS, :2][:, None].repeat(1, num_modes, 1, 1)


def lateral_shift(gt: TargetGroundTruth, metres: float) -> torch.Tensor:
    """[R, 16, 2] offset of `metres` to the left of each agent's heading."""
    h = gt.states[:, POINTS, 2]
    return torch.stack([-torch.sin(h), torch.cos(h)], dim=-1) * metres


def rotation(angle: float) -> torch.Tensor:
    """2x2 rotation matrix."""
    return torch.tensor([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]], dtype=torch.float64)
