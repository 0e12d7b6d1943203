"""Per-horizon displacement error of the one-step predictions (paper Table 6).

Predictions are the checkpoint's 6 NMS'd modes (its inference steps and tau), metres, at 10 Hz.
For each target the best mode k* is the one with the lowest ADE over all valid future steps
(the whole 8 s); every column uses that one mode. At horizon h seconds (step 10 h - 1 of the
future) the displacement error is |pred_k*(h) - gt(h)| over the targets valid at that step;
we report its mean, median, 95th and 99th percentiles (numpy linear interpolation). Cum. ADE at h
is the mean over targets of mode k*'s error averaged over the valid steps up to h. `minADE_h`
(min over modes of the ADE up to h, chosen per horizon) is given beside it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from flows.analysis.common import AnalysisInputs, AnalysisResult, cat, describe_inputs, summary
from flows.analysis.predictions import predicted_batches
from flows.analysis.report import markdown_table

DEFAULT_HORIZONS = (1, 3, 5, 8)
STEPS_PER_SECOND = 10
PAPER = [  # horizon s, mean, median, p95, p99, cumulative ADE
    (1, 0.16, 0.13, 0.49, 0.84, 0.09),
    (3, 0.50, 0.46, 1.66, 2.57, 0.26),
    (5, 0.69, 0.66, 2.30, 3.57, 0.40),
    (8, 1.52, 1.50, 5.42, 8.39, 0.58),
]


def horizon_errors(trajectory: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor,
                   horizons: Sequence[int]) -> dict[int, dict[str, torch.Tensor]]:
    """trajectory [R, K, T, 2], gt [R, T, 2], valid [R, T] -> per horizon: `fde` [R_h], `cum_ade` [R_h'], `min_ade` [R_h']."""
    err = torch.linalg.vector_norm(trajectory - gt[:, None], dim=-1)  # [R, K, T]
    w = valid[:, None].to(err.dtype)
    ade_full = (err * w).sum(-1) / w.sum(-1).clamp(min=1)  # [R, K]
    k_star = ade_full.argmin(-1)  # [R]
    best = torch.gather(err, 1, k_star[:, None, None].expand(-1, 1, err.shape[-1]))[:, 0]  # [R, T]
    has_any = valid.any(-1)
    out = {}
    for h in horizons:
        step = STEPS_PER_SECOND * int(h) - 1
        if step >= err.shape[-1]:
            raise ValueError(f"horizon {h} s is beyond the {err.shape[-1]} predicted steps")
        vh = valid[:, : step + 1].to(err.dtype)
        count = vh.sum(-1)
        ok = has_any & (count > 0)
        cum = (best[:, : step + 1] * vh).sum(-1) / count.clamp(min=1)
        ade_h = (err[..., : step + 1] * vh[:, None]).sum(-1) / count[:, None].clamp(min=1)
        out[int(h)] = {"fde": best[:, step][valid[:, step] & has_any], "cum_ade": cum[ok],
                       "min_ade": ade_h.min(-1).values[ok]}
    return out


def analyze(inputs: AnalysisInputs, horizons: Sequence[int] = DEFAULT_HORIZONS,
            steps: int | None = None, tau: float | None = None) -> AnalysisResult:
    """`flows analyze horizon`: Table 6 for this checkpoint."""
    parts: dict[int, dict[str, list]] = {int(h): {"fde": [], "cum_ade": [], "min_ade": []} for h in horizons}
    for batch, out, _ in predicted_batches(inputs, steps, tau):
        mask = batch["target_mask"].bool()
        per = horizon_errors(out["trajectory"][mask].double(), batch["target_future"][mask].double(),
                             batch["target_future_valid"][mask].bool(), horizons)
        for h, vals in per.items():
            for q, v in vals.items():
                parts[h][q].append(v)
    rows: list[dict[str, Any]] = []
    for h, vals in parts.items():
        fde, cum, mn = cat(vals["fde"]), cat(vals["cum_ade"]), cat(vals["min_ade"])
        s = summary(fde)
        rows.append({"horizon_s": h, "mean": s["mean"], "median": s["median"], "p95": s["p95"], "p99": s["p99"],
                     "targets": s["count"], "cum_ade": float(cum.mean()) if cum.size else None,
                     "min_ade_h": float(mn.mean()) if mn.size else None})
    data = {"kind": "horizon", "inputs": describe_inputs(inputs), "best_mode": "lowest ADE over the full 8 s",
            "units": "metres", "definitions": __doc__.strip(), "rows": rows,
            "paper_womd": [dict(zip(("horizon_s", "mean", "median", "p95", "p99", "cum_ade"), r, strict=True)) for r in PAPER]}
    table = markdown_table(["horizon", "mean", "median", "95th", "99th", "cum. ADE", "minADE@h", "n"],
                           [[f"{r['horizon_s']} s", r["mean"], r["median"], r["p95"], r["p99"], r["cum_ade"],
                             r["min_ade_h"], r["targets"]] for r in rows], digits=3)
    return AnalysisResult("horizon", data, table)


def percentile(values: np.ndarray, q: float) -> float:
    """Linear-interpolation percentile (numpy's default), exposed for the tests and the bench."""
    return float(np.percentile(np.asarray(values, dtype=np.float64), q))
