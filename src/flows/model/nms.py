"""Greedy endpoint NMS with a length-adaptive threshold; always returns exactly num_out trajectories."""

from __future__ import annotations

import torch

# Defaults of `model.nms` (configs/model/flows.yaml): 6 kept, the paper's threshold range
# [2.5, 3.5] m, rising linearly with the top trajectory's path length from 10 m to 50 m.
NUM_OUT = 6
THR_MIN, THR_MAX = 2.5, 3.5
LENGTH_MIN, LENGTH_MAX = 10.0, 50.0


def pairwise_sq_dist(points: torch.Tensor) -> torch.Tensor:
    """points [..., P, 2] -> squared distances [..., P, P], exact in float32.

    torch.cdist switches to a matrix-product formula above 25 points, whose float32 rounding
    (|x|^2 eps, ~1e-4 m^2 at 50 m) would move candidates across the thresholds.
    """
    p = points.float()
    dx = p[..., :, None, 0] - p[..., None, :, 0]
    dy = p[..., :, None, 1] - p[..., None, :, 1]
    return dx * dx + dy * dy


def adaptive_threshold(
    top_traj: torch.Tensor, thr_min: float, thr_max: float, length_min: float, length_max: float
) -> torch.Tensor:
    """top_traj [..., T, 2] metres -> threshold [...] scaled linearly with its path length, clamped to [thr_min, thr_max]."""
    start = torch.zeros_like(top_traj[..., :1, :])
    path = torch.cat([start, top_traj], dim=-2)
    length = (path[..., 1:, :] - path[..., :-1, :]).norm(dim=-1).sum(-1)
    frac = ((length - length_min) / max(length_max - length_min, 1e-6)).clamp(0.0, 1.0)
    return thr_min + (thr_max - thr_min) * frac


def nms(
    traj: torch.Tensor,
    score: torch.Tensor,
    num_out: int = NUM_OUT,
    thr_min: float = THR_MIN,
    thr_max: float = THR_MAX,
    length_min: float = LENGTH_MIN,
    length_max: float = LENGTH_MAX,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """traj [B, N, Q, T, 2] metres, score [B, N, Q] logits -> (traj [B, N, 6, T, 2], prob [B, N, 6], index [B, N, 6]).

    Greedy: repeatedly keep the best unsuppressed candidate and suppress every candidate whose
    endpoint lies within the threshold of it. When fewer than num_out survive, the remaining
    slots take the best not-yet-kept candidates in score order. prob = softmax of kept scores.
    """
    Q = traj.shape[2]
    if Q < num_out:
        raise ValueError(f"nms: need at least num_out={num_out} candidates, got Q={Q}")
    end = traj[..., -1, :]  # [B, N, Q, 2]
    dist2 = pairwise_sq_dist(end)  # [B, N, Q, Q]
    order = score.argsort(dim=-1, descending=True)
    top = torch.gather(traj, 2, order[..., :1, None, None].expand(-1, -1, 1, *traj.shape[-2:])).squeeze(2)
    thr = adaptive_threshold(top, thr_min, thr_max, length_min, length_max)  # [B, N]
    close = dist2 < (thr * thr)[..., None, None]
    neg_inf = torch.finfo(score.dtype).min
    available = torch.ones_like(score, dtype=torch.bool)
    taken = torch.zeros_like(score, dtype=torch.bool)
    picks = []
    for _ in range(num_out):  # loop over output slots, vectorised over scenes, targets and candidates
        pick_free = torch.where(available, score, neg_inf).argmax(-1)  # [B, N]
        pick_pad = torch.where(taken, neg_inf, score).argmax(-1)
        pick = torch.where(available.any(-1), pick_free, pick_pad)
        picks.append(pick)
        taken = taken.scatter(-1, pick[..., None], True)
        suppressed = torch.gather(close, 2, pick[..., None, None].expand(-1, -1, 1, Q)).squeeze(2)
        available = available & ~suppressed & ~taken
    index = torch.stack(picks, dim=-1)  # [B, N, num_out]
    out = torch.gather(traj, 2, index[..., None, None].expand(-1, -1, -1, *traj.shape[-2:]))
    kept_score = torch.gather(score, 2, index)
    return out, kept_score.softmax(-1), index
