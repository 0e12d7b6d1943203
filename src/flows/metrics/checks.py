"""Refusals of the metrics: predictions that are not finite, evaluations without any ground truth.

A metric that silently drops a row (a NaN distance is "no measurement") reports a better score
for worse predictions; every row that enters `MotionMetrics` must therefore be finite.
"""

from __future__ import annotations

import torch

from flows.metrics.ground_truth import TargetGroundTruth

MAX_LISTED = 8


class MetricsError(ValueError):
    """Predictions or ground truth the metrics cannot score honestly (names the rows)."""


def _row_names(gt: TargetGroundTruth, rows: list[int]) -> str:
    names = []
    for r in rows[:MAX_LISTED]:
        scene = int(gt.scene_index[r])
        sid = gt.scenario_ids[scene] if scene < len(gt.scenario_ids) else f"scene {scene}"
        oid = f" object {int(gt.object_id[r])}" if gt.object_id is not None and r < len(gt.object_id) else ""
        names.append(f"scenario {sid}{oid}")
    more = f" and {len(rows) - MAX_LISTED} more" if len(rows) > MAX_LISTED else ""
    return ", ".join(names) + more


def check_finite_predictions(trajectory: torch.Tensor, score: torch.Tensor, gt: TargetGroundTruth) -> None:
    """Raise MetricsError naming every row whose trajectory [R, K, T, 2] or score [R, K] is NaN or infinite."""
    bad_traj = ~torch.isfinite(trajectory).reshape(trajectory.shape[0], -1).all(dim=1)
    bad_score = ~torch.isfinite(score).reshape(score.shape[0], -1).all(dim=1)
    bad = torch.nonzero(bad_traj | bad_score, as_tuple=False).flatten().tolist()
    if bad:
        what = "trajectory" if bool(bad_traj.any()) else "score"
        if bool(bad_traj.any()) and bool(bad_score.any()):
            what = "trajectory and score"
        raise MetricsError(
            f"{len(bad)} of {trajectory.shape[0]} predicted agents have NaN or infinite {what} values "
            f"({_row_names(gt, bad)}); no metric is computed from them"
        )


def check_finite_ground_truth(gt: TargetGroundTruth) -> None:
    """Raise MetricsError naming the targets whose ground truth is NaN or infinite at a valid step."""
    bad_state = (~torch.isfinite(gt.states) & gt.valid[..., None]).reshape(gt.states.shape[0], -1).any(dim=1)
    bad = torch.nonzero(bad_state, as_tuple=False).flatten().tolist()
    if bad:
        raise MetricsError(f"{len(bad)} targets have NaN or infinite ground truth at valid steps "
                           f"({_row_names(gt, bad)}): the scenarios are damaged")
    bad_box = ~torch.isfinite(gt.boxes) & gt.box_valid[..., None]
    if bool(bad_box.any()):
        scene = int(torch.nonzero(bad_box, as_tuple=False)[0, 0])
        sid = gt.scenario_ids[scene] if scene < len(gt.scenario_ids) else f"scene {scene}"
        raise MetricsError(f"scenario {sid}: an object's box is NaN or infinite at a valid step")


def measured_agents(report: dict) -> int:
    """How many (agent, horizon) minADE measurements the report's breakdowns rest on."""
    return sum(int(v.get("counts", {}).get("minADE", 0)) for v in report.get("breakdowns", {}).values())


def require_ground_truth(report: dict, source: str) -> None:
    """Raise MetricsError when no evaluated agent had a valid ground-truth future (every metric would be 0)."""
    if measured_agents(report) == 0:
        raise MetricsError(
            f"{source}: no target has a valid ground-truth future (a test split?): nothing to measure; "
            "use `flows predict` / `flows submit` for splits without ground truth"
        )
