"""Transport distance of prior anchors vs N(0, I) starts and one-step displacement magnitudes (paper eq. 5, Fig. 4).

Everything is in the normalised space the field works in (per-type, per-step standardised
futures, docs/decisions.md "Trajectory normalisation"), over targets whose 80 future steps are all valid, with the l2 norm over
the whole trajectory in R^{T x 2} (eq. 5). `rms` columns divide that norm by sqrt(2T).

- `prior`: min_k ||Y - A_k|| over the checkpoint's Q = K*S anchors (drawn at `tau`).
- `gaussian`: ||Y - Z|| for one Z ~ N(0, I) per target (eq. 5's right-hand side).
- `gaussian_min_q`: min over Q draws of Z (the same number of candidates as the prior).
- `displacement`: ||s_psi(X_0, 0, 1, c)|| over every candidate of the start this checkpoint was
  trained from (anchors when the prior is enabled, N(0, I) when it is not; the field never saw
  the other start, so that one is not reported).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from flows.analysis.common import (
    AnalysisInputs,
    AnalysisResult,
    cat,
    describe_inputs,
    fully_valid_targets,
    sqrt_dim,
    summary,
    traj_l2,
)
from flows.analysis.report import markdown_table, new_figure

PAPER = {"prior_mean": 0.78, "gaussian_mean": 1.23, "reduction": 0.36,
         "displacement_prior_field": 1.10, "displacement_field_only": 1.72}


@torch.no_grad()
def transport_batch(model, batch: dict, tau: float, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
    """Per-target distances [R] (and per-candidate displacement norms [R*Q]) of one batch, normalised space."""
    ctx = model.encode(batch)
    base = model.base(ctx, tau, generator)
    y = model.normalizer.normalize(batch["target_future"], batch["target_type"])  # [B, N, T, 2]
    sel = fully_valid_targets(batch)  # [B, N]
    B, N, Q, T, _ = base.anchors.shape
    z = torch.randn((B, N, Q, T, 2), generator=generator, device=y.device, dtype=y.dtype)
    gauss = traj_l2(y[:, :, None] - z)  # [B, N, Q]
    out = {"gaussian": gauss[..., 0][sel], "gaussian_min_q": gauss.min(-1).values[sel]}
    if model.prior_enabled:
        out["prior"] = traj_l2(y[:, :, None] - base.anchors).min(-1).values[sel]
    if model.field_enabled:
        t = torch.zeros((B, N, Q), device=y.device, dtype=y.dtype)
        s = model.step_field(base.anchors, t, 1.0, base.slot, ctx, base.anchors)  # [B, N, Q, T, 2]
        out["displacement"] = traj_l2(s)[sel].reshape(-1)
    return out


def collect(inputs: AnalysisInputs, tau: float | None = None) -> dict[str, np.ndarray]:
    """Every batch's distances, concatenated (float64 numpy arrays)."""
    model = inputs.model
    tau = float(inputs.inference.get("tau", 0.0) if tau is None else tau)
    gen = inputs.generator()
    parts: dict[str, list[torch.Tensor]] = {}
    for batch in inputs.batches():
        for k, v in transport_batch(model, batch, tau, gen).items():
            parts.setdefault(k, []).append(v)
    return {k: cat(v) for k, v in parts.items()}


def summarize(values: dict[str, np.ndarray], future_steps: int) -> dict[str, Any]:
    """Summaries (l2 and rms), the relative reduction of the mean and histogram-ready arrays."""
    root = sqrt_dim(future_steps)
    out: dict[str, Any] = {"l2": {}, "rms": {}}
    for k, v in values.items():
        out["l2"][k] = summary(v)
        out["rms"][k] = summary(v / root)
    if "prior" in values and values["prior"].size:
        out["reduction_vs_gaussian"] = float(1.0 - values["prior"].mean() / values["gaussian"].mean())
        out["reduction_vs_gaussian_min_q"] = float(1.0 - values["prior"].mean() / values["gaussian_min_q"].mean())
    return out


def figure(values: dict[str, np.ndarray], future_steps: int, reference: dict[str, np.ndarray] | None = None,
           labels: tuple[str, str] = ("this checkpoint", "reference")):
    """Fig. 4: left, min transport distance prior vs Gaussian; right, one-step displacement magnitudes (rms units)."""
    root = sqrt_dim(future_steps)
    fig, (left, right) = new_figure(2)
    series = [("prior", "learned prior min_k |Y - A_k|", "tab:blue"), ("gaussian", "N(0, I) |Y - Z|", "tab:red")]
    for key, label, color in series:
        if key in values and values[key].size:
            v = values[key] / root
            left.hist(v, bins=40, alpha=0.55, color=color, label=f"{label} (mean {v.mean():.2f})")
    left.set_xlabel("transport distance (rms per coordinate, normalised)")
    left.set_ylabel("targets")
    if left.get_legend_handles_labels()[0]:
        left.legend(fontsize=7)
    disp = [(values.get("displacement"), labels[0], "tab:blue")]
    if reference is not None:
        disp.append((reference.get("displacement"), labels[1], "tab:red"))
    for v, label, color in disp:
        if v is not None and v.size:
            v = v / root
            right.hist(v, bins=40, alpha=0.55, color=color, label=f"{label} (mean {v.mean():.2f})")
    right.set_xlabel("|s_psi(X0, 0, 1, c)| (rms per coordinate)")
    right.set_ylabel("candidates")
    if right.get_legend_handles_labels()[0]:
        right.legend(fontsize=7)
    fig.suptitle("Transport distance and one-step displacement (normalised space)")
    return fig


def markdown(stats: dict[str, Any], reference_stats: dict[str, Any] | None = None) -> str:
    """The table of means (l2 and rms) beside the paper's Fig. 4 means."""
    names = [("prior", "prior min_k |Y - A_k|"), ("gaussian", "Gaussian |Y - Z|"),
             ("gaussian_min_q", "Gaussian min over Q draws"), ("displacement", "|s_psi(X0, 0, 1)| (this ckpt)")]
    rows = []
    for key, label in names:
        if key in stats["l2"]:
            s, r = stats["l2"][key], stats["rms"][key]
            rows.append([label, s["count"], s["mean"], s["median"], r["mean"], r["median"]])
    if reference_stats is not None and "displacement" in reference_stats["l2"]:
        s, r = reference_stats["l2"]["displacement"], reference_stats["rms"]["displacement"]
        rows.append(["|s_psi(X0, 0, 1)| (reference ckpt)", s["count"], s["mean"], s["median"], r["mean"], r["median"]])
    text = markdown_table(["quantity", "n", "mean l2", "median l2", "mean rms", "median rms"], rows)
    if "reduction_vs_gaussian" in stats:
        text += (f"\n\nMean transport reduction of the prior vs one Gaussian draw: "
                 f"{100 * stats['reduction_vs_gaussian']:.1f} % (paper, WOMD: 36 %, 0.78 vs 1.23); "
                 f"vs the best of Q Gaussian draws: {100 * stats['reduction_vs_gaussian_min_q']:.1f} %.")
    return text


def analyze(inputs: AnalysisInputs, tau: float | None = None, reference: AnalysisInputs | None = None,
            labels: tuple[str, str] = ("this checkpoint", "reference")) -> AnalysisResult:
    """`flows analyze transport`: distances, their summaries, Fig. 4 (labels: this / reference checkpoint) and the table."""
    T = inputs.model.future_steps
    tau = float(inputs.inference.get("tau", 0.0) if tau is None else tau)
    values = collect(inputs, tau)
    stats = summarize(values, T)
    data: dict[str, Any] = {"kind": "transport", "inputs": describe_inputs(inputs), "space": "normalised",
                            "norm": "l2 over T x 2 (rms = l2 / sqrt(2T))", "tau": tau, **stats, "paper_womd": PAPER}
    ref_values = ref_stats = None
    if reference is not None:
        ref_values = collect(reference, tau)
        ref_stats = summarize(ref_values, T)
        data["reference"] = {"inputs": describe_inputs(reference), **ref_stats}
    fig = figure(values, T, ref_values, labels)
    return AnalysisResult("transport", data, markdown(stats, ref_stats), fig, {"values": values})
