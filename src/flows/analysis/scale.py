"""Scale-aware displacement along the flow path (paper Table 5).

For a target with ground truth Y and its paired start A, the straight path is
X_t = (1 - t) A + t Y. A step of size d from X_t predicts the displacement
Delta = d * s_psi(X_t, t, d, c), so that X_{t+d} = X_t + Delta (eq. 13). Along the straight path the
exact displacement over the same step is d (Y - A); Table 5 queries (t, d) with t + d = 1, where
that equals the remaining displacement to the ground truth, Y - X_t = (1 - t)(Y - A) (its target
column falls as 1 - t: 0.730, 0.548, 0.365, 0.183). We report, per (t, d), the means over targets of
|Delta| (the paper's |s_psi|), |target| = |d (Y - A)|, cos(Delta, target) and l2 = |Delta - target|
(for t + d = 1 the endpoint error |X_t + Delta - Y|, which the paper finds constant in t), plus the
raw velocity norm |s_psi|. Norms are l2 over R^{T x 2} in normalised space (rms = l2 / sqrt(2T)),
over targets with every future step valid.

The paired start A is the candidate nearest to Y in that norm (the anchor behind the min-transport
distance of eq. 5); for a checkpoint without the prior it is the N(0, I) draw of the candidate
slot whose one-step prediction lands nearest to Y, the pairing its training uses (winner-take-all
over the query slots, flows.losses.objective).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch

from flows.analysis.common import (
    AnalysisInputs,
    AnalysisResult,
    cat,
    describe_inputs,
    fully_valid_targets,
    sqrt_dim,
    traj_cosine,
    traj_l2,
)
from flows.analysis.report import markdown_table

# t + d = 1 with jumps d the field is trained on (powers of two, FlowsModel.step_tokens); the paper's
# (0.25, 0.75) row queries a jump no consistency level trains, so (0.875, 0.125) stands in its place.
DEFAULT_POINTS = ((0.0, 1.0), (0.5, 0.5), (0.75, 0.25), (0.875, 0.125))
PAPER = [  # t, d, |s|, |tgt|, cos, l2
    (0.00, 1.00, 0.729, 0.730, 0.96, 0.160),
    (0.25, 0.75, 0.556, 0.548, 0.93, 0.158),
    (0.50, 0.50, 0.389, 0.365, 0.87, 0.161),
    (0.75, 0.25, 0.240, 0.183, 0.67, 0.164),
]
QUANTITIES = ("displacement", "target", "cosine", "l2", "velocity")


def paired_start(model, base, y: torch.Tensor, ctx=None) -> tuple[torch.Tensor, torch.Tensor]:
    """(A [B, N, T, 2], slot [B, N]): the anchor nearest to y, or (no prior) the N(0, I) draw whose one-step prediction is."""
    ref = base.anchors if model.prior_enabled else model.refine(base.anchors, base.slot, ctx, 1)
    idx = traj_l2(y[:, :, None] - ref).argmin(-1)  # [B, N]
    T = y.shape[2]
    a = torch.gather(base.anchors, 2, idx[:, :, None, None, None].expand(-1, -1, 1, T, 2))[:, :, 0]
    return a, torch.gather(base.slot, 2, idx[..., None])[..., 0]


@torch.no_grad()
def scale_batch(model, batch: dict, points: Sequence[tuple[float, float]], tau: float,
                generator: torch.Generator | None = None) -> dict[tuple[float, float], dict[str, torch.Tensor]]:
    """Per (t, d): per-target [R] displacement, target, cosine, l2 and velocity norms of one batch."""
    ctx = model.encode(batch)
    base = model.base(ctx, tau, generator)
    y = model.normalizer.normalize(batch["target_future"], batch["target_type"])  # [B, N, T, 2]
    sel = fully_valid_targets(batch)
    a, slot = paired_start(model, base, y, ctx)
    out = {}
    for t, d in points:
        x_t = (1.0 - t) * a + t * y
        tt = torch.full(y.shape[:2] + (1,), float(t), device=y.device, dtype=y.dtype)
        s = model.step_field(x_t[:, :, None], tt, float(d), slot[..., None], ctx, a[:, :, None])[:, :, 0]
        delta, target = d * s, d * (y - a)
        out[(t, d)] = {
            "displacement": traj_l2(delta)[sel], "target": traj_l2(target)[sel],
            "cosine": traj_cosine(delta, target)[sel], "l2": traj_l2(delta - target)[sel],
            "velocity": traj_l2(s)[sel],
        }
    return out


def analyze(inputs: AnalysisInputs, points: Sequence[tuple[float, float]] = DEFAULT_POINTS,
            tau: float | None = None) -> AnalysisResult:
    """`flows analyze scale`: Table 5 for this checkpoint."""
    model = inputs.model
    if not model.field_enabled:
        raise ValueError(f"{inputs.ckpt}: the checkpoint has no displacement field (field.enabled false)")
    for t, d in points:
        if not (0.0 <= t <= 1.0 and 0.0 < d <= 1.0):
            raise ValueError(f"scale points: expected 0 <= t <= 1 and 0 < d <= 1, got t={t}, d={d}")
    tau = float(inputs.inference.get("tau", 0.0) if tau is None else tau)
    gen = inputs.generator()
    parts: dict[tuple[float, float], dict[str, list]] = {p: {q: [] for q in QUANTITIES} for p in points}
    for batch in inputs.batches():
        for p, vals in scale_batch(model, batch, points, tau, gen).items():
            for q, v in vals.items():
                parts[p][q].append(v)
    root = sqrt_dim(model.future_steps)
    rows: list[dict[str, Any]] = []
    for (t, d), vals in parts.items():
        arr = {q: cat(v) for q, v in vals.items()}
        n = int(arr["cosine"].size)
        row: dict[str, Any] = {"t": t, "d": d, "targets": n}
        for q in QUANTITIES:
            row[q] = float(arr[q].mean()) if n else None
            if q != "cosine":
                row[f"{q}_rms"] = float(arr[q].mean() / root) if n else None
        rows.append(row)
    data = {"kind": "scale", "inputs": describe_inputs(inputs), "tau": tau, "space": "normalised",
            "definitions": __doc__.strip(), "rows": rows,
            "paper_womd": [dict(zip(("t", "d", "displacement", "target", "cosine", "l2"), r, strict=True)) for r in PAPER]}
    table = markdown_table(
        ["t", "d", "|d s_psi| (rms)", "|tgt| (rms)", "cos", "l2 (rms)", "|d s_psi| (l2)", "|tgt| (l2)", "l2", "n"],
        [[f"{r['t']:.2f}", f"{r['d']:.2f}", r["displacement_rms"], r["target_rms"], r["cosine"], r["l2_rms"],
          r["displacement"], r["target"], r["l2"], r["targets"]] for r in rows], digits=3)
    return AnalysisResult("scale", data, table)
