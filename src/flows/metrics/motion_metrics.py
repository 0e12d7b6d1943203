"""`MotionMetrics`: the WOMD motion metrics as one torchmetrics Metric (DDP: sums summed, samples gathered)."""

from __future__ import annotations

import torch
from torchmetrics import Metric
from torchmetrics.utilities import dim_zero_cat

from flows.metrics import config as C
from flows.metrics.agent_stats import compute_agent_stats
from flows.metrics.average_precision import mean_average_precision
from flows.metrics.checks import check_finite_ground_truth, check_finite_predictions
from flows.metrics.ground_truth import TargetGroundTruth
from flows.metrics.report import build_report

NUM_TYPES = len(C.OBJECT_TYPE_CODES)
NUM_STEPS = len(C.MEASUREMENT_STEPS)
# Order of the scalar accumulators in `sums` / `counts`.
SCALAR_METRICS = ("minADE", "minFDE", "MissRate", "OverlapRate")


class MotionMetrics(Metric):
    """minADE, minFDE, MissRate, OverlapRate, mAP and soft mAP per object type x horizon (official rules).

    `update(trajectory [R, K, 80|16, 2], score [R, K], gt: TargetGroundTruth)` with predictions in
    the GT's frame; `compute()` returns the report dict of `flows.metrics.report.build_report`.
    """

    full_state_update = False
    higher_is_better = None

    def __init__(self, **kwargs) -> None:
        super().__init__(**kwargs)
        self.add_state("sums", torch.zeros(NUM_TYPES, NUM_STEPS, 4, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("counts", torch.zeros(NUM_TYPES, NUM_STEPS, 4, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("agents", torch.zeros(NUM_TYPES, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state(
            "num_trajectories",
            torch.zeros(NUM_TYPES, NUM_STEPS, C.NUM_TRAJECTORY_TYPES, dtype=torch.float64),
            dist_reduce_fx="sum",
        )
        # Pooled mAP samples: pool key ((type * 3 + step) * 8 + bucket), float32 confidence, flags.
        self.add_state("sample_key", [], dist_reduce_fx="cat")
        self.add_state("sample_score", [], dist_reduce_fx="cat")
        self.add_state("sample_tp", [], dist_reduce_fx="cat")
        self.add_state("sample_duplicate", [], dist_reduce_fx="cat")

    def update(self, trajectory: torch.Tensor, score: torch.Tensor, gt: TargetGroundTruth) -> None:
        """Add R agents: trajectory [R, K, 80|16, 2], score [R, K], both in the frame of `gt`.

        Raises MetricsError when a row is not finite (a NaN distance would silently drop the row).
        """
        check_finite_predictions(trajectory, score, gt)
        check_finite_ground_truth(gt)
        stats = compute_agent_stats(trajectory, score, gt)
        device = self.sums.device
        codes = torch.tensor(C.OBJECT_TYPE_CODES, device=stats.object_type.device)
        type_index = torch.nonzero(stats.object_type[:, None] == codes[None, :], as_tuple=False)
        agent, tidx = type_index[:, 0], type_index[:, 1]  # agents of a reported type only
        values = torch.stack([stats.min_ade, stats.min_fde, stats.miss, stats.overlap], dim=-1)[agent]  # [R', 3, 4]
        present = ~torch.isnan(values)
        sums = torch.zeros(NUM_TYPES, NUM_STEPS, 4, dtype=torch.float64, device=values.device)
        counts = torch.zeros_like(sums)
        sums.index_add_(0, tidx, torch.where(present, values, 0.0))
        counts.index_add_(0, tidx, present.to(torch.float64))
        self.sums += sums.to(device)
        self.counts += counts.to(device)
        self.agents += torch.bincount(tidx, minlength=NUM_TYPES).to(device=device, dtype=torch.float64)

        valid = stats.sample_valid[agent]  # [R', 3, K6]
        bucket = stats.bucket[agent].clamp(min=0)
        step = torch.arange(NUM_STEPS, device=valid.device)
        agent_key = (tidx[:, None] * NUM_STEPS + step[None, :]) * C.NUM_TRAJECTORY_TYPES + bucket[:, None]  # [R', 3]
        has_samples = valid.any(dim=-1)
        traj_counts = torch.bincount(agent_key[has_samples], minlength=self.num_trajectories.numel())
        self.num_trajectories += traj_counts.reshape(self.num_trajectories.shape).to(device=device, dtype=torch.float64)
        key = agent_key[..., None].expand_as(valid)[valid]
        self.sample_key.append(key.to(device))
        # The official samples hold float confidences: compare them in float32.
        self.sample_score.append(stats.sample_score[agent][valid].to(device=device, dtype=torch.float32))
        self.sample_tp.append(stats.sample_tp[agent][valid].to(device))
        self.sample_duplicate.append(stats.sample_duplicate[agent][valid].to(device))

    def _samples(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        if isinstance(self.sample_key, list) and not self.sample_key:
            empty = torch.zeros(0, device=self.sums.device)
            return empty.long(), empty.float(), empty.bool(), empty.bool()
        return (
            dim_zero_cat(self.sample_key).long(),
            dim_zero_cat(self.sample_score).float(),
            dim_zero_cat(self.sample_tp).bool(),
            dim_zero_cat(self.sample_duplicate).bool(),
        )

    def compute(self) -> dict:
        """The report: `breakdowns` (with counts), `op_breakdowns`, `by_object_type`, `by_horizon`, `average`."""
        key, score, tp, duplicate = self._samples()
        pool = key // C.NUM_TRAJECTORY_TYPES
        bucket = key % C.NUM_TRAJECTORY_TYPES
        values: dict[tuple[int, int], dict] = {}
        for t in range(NUM_TYPES):
            if self.agents[t] <= 0:
                continue
            for s in range(NUM_STEPS):
                sel = pool == t * NUM_STEPS + s
                soft = sel & ~duplicate
                num_traj = self.num_trajectories[t, s].cpu()
                entry = {}
                for m, name in enumerate(SCALAR_METRICS):
                    count = float(self.counts[t, s, m])
                    entry[name] = float(self.sums[t, s, m]) / count if count > 0 else 0.0
                entry["mAP"] = mean_average_precision(score[sel].cpu(), tp[sel].cpu(), bucket[sel].cpu(), num_traj)
                entry["soft_mAP"] = mean_average_precision(
                    score[soft].cpu(), tp[soft].cpu(), bucket[soft].cpu(), num_traj
                )
                entry["counts"] = {
                    "agents": int(self.agents[t]),
                    **{name: int(self.counts[t, s, m]) for m, name in enumerate(SCALAR_METRICS)},
                    "mAP_gt_trajectories": int(num_traj.sum()),
                    "mAP_samples": int(sel.sum()),
                    "soft_mAP_samples": int(soft.sum()),
                }
                values[(t, s)] = entry
        return build_report(values)
