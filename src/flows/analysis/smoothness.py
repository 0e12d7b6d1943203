"""Smoothness of the predicted trajectories beside the ground truth's: the mean absolute second difference.

For a trajectory p_0 .. p_{T-1} (metres, 10 Hz, the target's frame) the second difference at step i
is |p_{i+1} - 2 p_i + p_{i-1}| (Euclidean norm, metres per step squared; divide by 0.01 s^2 for an
acceleration in m/s^2). A trajectory's roughness is the mean over its interior steps; for the
ground truth only steps whose three points are valid count, and targets with no such step are left
out of it. Predictions are the checkpoint's 6 modes after NMS (all modes weighted equally) and,
separately, the best mode (lowest ADE to the ground truth). `ratio` is the predictions' mean over
the ground truth's mean on the same targets: a smooth predictor sits near 1, a jagged one far above.
"""

from __future__ import annotations

from typing import Any

import torch

from flows.analysis.common import AnalysisInputs, AnalysisResult, describe_inputs
from flows.analysis.predictions import predicted_batches
from flows.analysis.report import markdown_table


def second_difference(traj: torch.Tensor, valid: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """traj [..., T, 2], valid [..., T] -> (mean |second difference| [...], has_any [...] bool)."""
    dd = torch.linalg.vector_norm(traj[..., 2:, :] - 2.0 * traj[..., 1:-1, :] + traj[..., :-2, :], dim=-1)  # [..., T-2]
    if valid is None:
        w = torch.ones_like(dd)
    else:
        w = (valid[..., 2:] & valid[..., 1:-1] & valid[..., :-2]).to(dd.dtype)
    count = w.sum(-1)
    return (dd * w).sum(-1) / count.clamp(min=1), count > 0


def analyze(inputs: AnalysisInputs, steps: int | None = None, tau: float | None = None) -> AnalysisResult:
    """`flows analyze smoothness`: roughness of the predictions and of the ground truth on the same targets."""
    pred_all, pred_best, gt_all = [], [], []
    for batch, out, _ in predicted_batches(inputs, steps, tau):
        mask = batch["target_mask"].bool()
        traj = out["trajectory"][mask].double()  # [R, 6, T, 2]
        gt = batch["target_future"][mask].double()  # [R, T, 2]
        valid = batch["target_future_valid"][mask].bool()  # [R, T]
        gt_rough, ok = second_difference(gt, valid)
        rough = second_difference(traj)[0]  # [R, 6]
        err = torch.linalg.vector_norm(traj - gt[:, None], dim=-1)
        w = valid[:, None].to(err.dtype)
        best = ((err * w).sum(-1) / w.sum(-1).clamp(min=1)).argmin(-1)  # [R]
        pred_all.append(rough.mean(-1)[ok])
        pred_best.append(rough.gather(1, best[:, None])[:, 0][ok])
        gt_all.append(gt_rough[ok])
    if not gt_all or sum(int(g.numel()) for g in gt_all) == 0:
        raise ValueError(f"{inputs.data}: no target with three consecutive valid future steps")
    p, pb, g = torch.cat(pred_all), torch.cat(pred_best), torch.cat(gt_all)
    row: dict[str, Any] = {
        "targets": int(g.numel()),
        "prediction": float(p.mean()), "best_mode": float(pb.mean()), "ground_truth": float(g.mean()),
        "ratio": float(p.mean() / g.mean()) if float(g.mean()) > 0 else None,
        "best_mode_ratio": float(pb.mean() / g.mean()) if float(g.mean()) > 0 else None,
    }
    data = {"kind": "smoothness", "inputs": describe_inputs(inputs), "units": "metres per step squared (10 Hz)",
            "definitions": __doc__.strip(), "rows": [row]}
    table = markdown_table(["targets", "predictions (6 modes)", "best mode", "ground truth", "ratio", "best-mode ratio"],
                           [[row["targets"], row["prediction"], row["best_mode"], row["ground_truth"], row["ratio"],
                             row["best_mode_ratio"]]], digits=4)
    return AnalysisResult("smoothness", data, table)
