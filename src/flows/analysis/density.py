"""Error by scene density (paper Table 4).

A scene's agent count is the number of its agents with a valid state at the current step
(`gt.box_current_valid`: every agent of the scene record, not the encoder's truncated set). Each
target falls in the bin of its scene. Per bin we report the official WOMD minADE / minFDE
(MotionMetrics on that bin's targets: 2 Hz points, averaged over object types and the 3/5/8 s
horizons) and the plain 10 Hz full-horizon values (min over the 6 modes of the ADE over valid
steps, and of the error at the last step for targets valid there), both in metres.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch

from flows.analysis.common import AnalysisInputs, AnalysisResult, cat, describe_inputs
from flows.analysis.predictions import gt_present, predicted_batches
from flows.analysis.report import markdown_table
from flows.metrics.ground_truth import from_batch
from flows.metrics.motion_metrics import MotionMetrics
from flows.model.frames import predictions_in_scene_frame

DEFAULT_BINS = ((1, 3), (4, 5), (6, None))
PAPER = [  # label, minADE prior+DF, minADE Gauss, minFDE prior+DF, minFDE Gauss, N
    ("Sparse (1-3)", 0.943, 0.983, 1.208, 1.265, 532),
    ("Medium (4-5)", 0.843, 0.894, 1.170, 1.206, 1371),
    ("Dense (6+)", 0.734, 0.756, 1.017, 1.059, 190269),
]


def parse_bins(text: str) -> tuple[tuple[int, int | None], ...]:
    """'1-3,4-5,6+' -> ((1, 3), (4, 5), (6, None)); bins must be increasing and disjoint."""
    bins: list[tuple[int, int | None]] = []
    for part in text.split(","):
        part = part.strip()
        try:
            if part.endswith("+"):
                lo, hi = int(part[:-1]), None
            elif "-" in part:
                a, b = part.split("-", 1)
                lo, hi = int(a), int(b)
            else:
                lo = hi = int(part)
        except ValueError as e:
            raise ValueError(f"--bins: cannot read {part!r} (expected e.g. '1-3,4-5,6+')") from e
        if hi is not None and hi < lo:
            raise ValueError(f"--bins: {part!r} has its upper end below its lower end")
        if bins and (bins[-1][1] is None or lo <= bins[-1][1]):
            raise ValueError(f"--bins: {part!r} overlaps or precedes the previous bin")
        bins.append((lo, hi))
    if not bins:
        raise ValueError("--bins: no bins given")
    return tuple(bins)


def bin_label(lo: int, hi: int | None) -> str:
    """'1-3', '6+', '4'."""
    return f"{lo}+" if hi is None else (str(lo) if hi == lo else f"{lo}-{hi}")


def bin_index(count: torch.Tensor, bins: Sequence[tuple[int, int | None]]) -> torch.Tensor:
    """Agent counts [...] -> bin index [...] (-1 outside every bin)."""
    idx = torch.full_like(count, -1)
    for i, (lo, hi) in enumerate(bins):
        inside = count >= lo if hi is None else (count >= lo) & (count <= hi)
        idx = torch.where(inside & (idx < 0), torch.full_like(idx, i), idx)
    return idx


def scene_agent_count(batch: dict) -> torch.Tensor:
    """[B] agents valid at the current step in each scene record."""
    return batch["gt"]["box_current_valid"].bool().sum(-1)


def plain_errors(trajectory: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """[R, K, T, 2], [R, T, 2], [R, T] -> (minADE [R] NaN without valid steps, minFDE [R] NaN if the last step is invalid)."""
    err = torch.linalg.vector_norm(trajectory - gt[:, None], dim=-1)  # [R, K, T]
    w = valid[:, None].to(err.dtype)
    n = w.sum(-1)
    ade = torch.where(n > 0, (err * w).sum(-1) / n.clamp(min=1), torch.full_like(n, float("nan"))).min(-1).values
    fde = torch.where(valid[:, -1], err[..., -1].min(-1).values, torch.full_like(ade, float("nan")))
    return ade, fde


def analyze(inputs: AnalysisInputs, bins: Sequence[tuple[int, int | None]] = DEFAULT_BINS,
            steps: int | None = None, tau: float | None = None) -> AnalysisResult:
    """`flows analyze density`: Table 4 for this checkpoint."""
    metrics = [MotionMetrics().to(inputs.device) for _ in bins]
    ade_parts: list[list] = [[] for _ in bins]
    fde_parts: list[list] = [[] for _ in bins]
    scenes = [0] * len(bins)
    for batch, out, _ in predicted_batches(inputs, steps, tau):
        gt_present(batch)
        scene_bin = bin_index(scene_agent_count(batch), bins)  # [B]
        for b in scene_bin.tolist():
            if b >= 0:
                scenes[b] += 1
        mask = batch["target_mask"].bool()
        target_bin = scene_bin[:, None].expand_as(mask)[mask]  # [R] in from_batch order
        traj_scene, score = predictions_in_scene_frame(out, batch)
        gt = from_batch(batch)
        ade, fde = plain_errors(out["trajectory"][mask].double(), batch["target_future"][mask].double(),
                                batch["target_future_valid"][mask].bool())
        for i in range(len(bins)):
            sel = target_bin == i
            if not bool(sel.any()):
                continue
            metrics[i].update(traj_scene[sel], score[sel], subset_gt(gt, sel))
            ade_parts[i].append(ade[sel])
            fde_parts[i].append(fde[sel])
    rows: list[dict[str, Any]] = []
    for i, (lo, hi) in enumerate(bins):
        ade, fde = cat(ade_parts[i]), cat(fde_parts[i])
        row: dict[str, Any] = {"bin": bin_label(lo, hi), "low": lo, "high": hi, "scenes": scenes[i],
                               "targets": int(ade.size)}
        if ade.size:
            avg = metrics[i].compute()["average"]
            row.update(minADE=avg["minADE"], minFDE=avg["minFDE"], mAP=avg["mAP"],
                       minADE_10hz=_nanmean(ade), minFDE_10hz=_nanmean(fde))
        rows.append(row)
    data = {"kind": "density", "inputs": describe_inputs(inputs), "count": "agents valid at the current step",
            "definitions": __doc__.strip(), "rows": rows,
            "paper_womd": [dict(zip(("bin", "minADE_prior_df", "minADE_gauss", "minFDE_prior_df", "minFDE_gauss", "N"), r,
                                    strict=True)) for r in PAPER]}
    table = markdown_table(["agents", "minADE", "minFDE", "minADE 10 Hz", "minFDE 10 Hz", "targets", "scenes"],
                           [[r["bin"], r.get("minADE"), r.get("minFDE"), r.get("minADE_10hz"), r.get("minFDE_10hz"),
                             r["targets"], r["scenes"]] for r in rows], digits=3)
    return AnalysisResult("density", data, table)


def _nanmean(v) -> float | None:
    import numpy as np

    v = v[~np.isnan(v)]
    return float(v.mean()) if v.size else None


def subset_gt(gt, sel: torch.Tensor):
    """The TargetGroundTruth of the selected targets (boxes and scenes kept whole)."""
    from flows.metrics.ground_truth import TargetGroundTruth

    return TargetGroundTruth(
        object_type=gt.object_type[sel], states=gt.states[sel], valid=gt.valid[sel], size=gt.size[sel],
        boxes=gt.boxes, box_valid=gt.box_valid, scene_index=gt.scene_index[sel], row=gt.row[sel],
        scenario_ids=gt.scenario_ids, object_id=gt.object_id[sel] if gt.object_id is not None else None,
    )
