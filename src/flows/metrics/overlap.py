"""Overlap of the most confident mode's boxes with the GT boxes of the other objects (ComputeOverlapRate)."""

from __future__ import annotations

import torch

from flows.metrics import config as C


def top_mode_index(score: torch.Tensor) -> torch.Tensor:
    """Official `GetNormalizedConfidences` + first arg-max over the first 6 entries.

    score: [R, K] raw confidences; all K modes enter the normalising sum, then the vector is cut
    (or zero-padded) to 6. A negative sum flips the order, as in the official code.
    """
    num_modes = score.shape[1]
    total = score.sum(dim=1, keepdim=True)
    uniform = torch.full_like(score, 1.0 / max(num_modes, 1))
    normalised = torch.where(total == 0, uniform, score / torch.where(total == 0, 1.0, total))
    cut = normalised[:, : C.MAX_PREDICTIONS]
    if cut.shape[1] < C.MAX_PREDICTIONS:
        pad = cut.new_zeros(cut.shape[0], C.MAX_PREDICTIONS - cut.shape[1])
        cut = torch.cat([cut, pad], dim=1)
    return torch.argmax(cut, dim=1)


def path_heading(points: torch.Tensor) -> torch.Tensor:
    """Heading at each point of a path: circular mean of the incoming and outgoing segment directions.

    points: [..., P, 2] -> [..., P]; the first and last points use their single segment.
    """
    segment = points[..., 1:, :] - points[..., :-1, :]
    angle = torch.atan2(segment[..., 1], segment[..., 0])  # [..., P-1]
    cos_a, sin_a = torch.cos(angle), torch.sin(angle)
    mean = torch.atan2(sin_a[..., :-1] + sin_a[..., 1:], cos_a[..., :-1] + cos_a[..., 1:])
    return torch.cat([angle[..., :1], mean, angle[..., -1:]], dim=-1)


def boxes_overlap(box_a: torch.Tensor, box_b: torch.Tensor) -> torch.Tensor:
    """Whether two oriented boxes intersect with positive area (separating-axis test, strict).

    box_*: [..., 5] x, y, length, width, heading (broadcastable). Returns [...] bool.
    Convex polygons share interior points iff no edge normal separates them weakly, so a strict
    projection overlap on all four axes plus positive sizes is the official `area > 0` test.
    """
    delta = box_b[..., :2] - box_a[..., :2]
    rel = box_b[..., 4] - box_a[..., 4]
    cos_r, sin_r = torch.cos(rel).abs(), torch.sin(rel).abs()
    la, wa, lb, wb = box_a[..., 2] / 2, box_a[..., 3] / 2, box_b[..., 2] / 2, box_b[..., 3] / 2
    ca, sa = torch.cos(box_a[..., 4]), torch.sin(box_a[..., 4])
    cb, sb = torch.cos(box_b[..., 4]), torch.sin(box_b[..., 4])
    # Centre distance projected on each box's axes.
    d_ua = (delta[..., 0] * ca + delta[..., 1] * sa).abs()
    d_na = (-delta[..., 0] * sa + delta[..., 1] * ca).abs()
    d_ub = (delta[..., 0] * cb + delta[..., 1] * sb).abs()
    d_nb = (-delta[..., 0] * sb + delta[..., 1] * cb).abs()
    sep = d_ua >= la + lb * cos_r + wb * sin_r
    sep |= d_na >= wa + lb * sin_r + wb * cos_r
    sep |= d_ub >= lb + la * cos_r + wa * sin_r
    sep |= d_nb >= wb + la * sin_r + wa * cos_r
    positive = (la > 0) & (wa > 0) & (lb > 0) & (wb > 0)
    return ~sep & positive


def overlap_per_point(
    path: torch.Tensor,  # [R, 16, 2] the top mode's points
    size: torch.Tensor,  # [R, 16, 2] the agent's own GT length, width at each point's step
    boxes: torch.Tensor,  # [S, A, 16, 5] GT boxes of every object of each scene
    box_valid: torch.Tensor,  # [S, A, 16] valid at the step and at the current step
    scene_index: torch.Tensor,  # [R] scene of each agent
    row: torch.Tensor,  # [R] the agent's own row in its scene (-1 if absent)
) -> torch.Tensor:
    """[R, 16] bool: the predicted box at point i overlaps some other valid object's GT box."""
    pred_box = torch.cat([path, size, path_heading(path)[..., None]], dim=-1)  # [R, 16, 5]
    num_rows = boxes.shape[1]
    others_valid = box_valid[scene_index]  # [R, A, 16]
    not_self = torch.arange(num_rows, device=path.device)[None, :] != row[:, None]
    others_valid = others_valid & not_self[..., None]
    other = boxes[scene_index]  # [R, A, 16, 5]
    # Cheap circumscribed-circle pre-check; only candidate pairs get the exact test.
    radius_pred = torch.hypot(size[..., 0], size[..., 1]) / 2  # [R, 16]
    radius_other = torch.hypot(other[..., 2], other[..., 3]) / 2  # [R, A, 16]
    dist2 = ((other[..., :2] - pred_box[:, None, :, :2]) ** 2).sum(-1)
    near = others_valid & (dist2 < (radius_pred[:, None] + radius_other) ** 2)
    agent, obj, point = torch.nonzero(near, as_tuple=True)
    hit = boxes_overlap(pred_box[agent, point], other[agent, obj, point])
    result = torch.zeros(path.shape[0], path.shape[1], dtype=torch.bool, device=path.device)
    result[agent[hit], point[hit]] = True
    return result
