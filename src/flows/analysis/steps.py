"""Quality-latency trade-off over the number of inference steps (paper Fig. 5).

For each n in `steps`, `FlowsModel.predict(batch, steps=n)` (n equal Euler steps of the
displacement field with d = 1/n, then scoring and NMS) is timed per batch (after one warm-up
call, CUDA synchronised, minimum over `repeats` calls) and scored with the official WOMD metrics. ms/scene is the predict
wall time (encoder included, data loading excluded) divided by the scenes.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from flows.analysis.common import AnalysisInputs, AnalysisResult, describe_inputs
from flows.analysis.predictions import metrics_pass
from flows.analysis.report import markdown_table, new_figure

DEFAULT_STEPS = (1, 2, 4, 8, 16)
PAPER = {"delta_mAP_1_to_16": 0.0017, "speedup_1_vs_16": 9.5, "ms_per_agent_1": 3.0, "ms_per_agent_16": 28.7}


def figure(rows: list[dict[str, Any]]):
    """Fig. 5: mAP (left axis) and ms/scene (right axis) against the number of steps."""
    fig, (ax,) = new_figure(1, width=5.5)
    n = [r["steps"] for r in rows]
    ax.plot(n, [r["mAP"] for r in rows], "o-", color="tab:blue", label="mAP")
    ax.set_xscale("log", base=2)
    ax.set_xticks(n, [str(v) for v in n])
    ax.set_xlabel("inference steps")
    ax.set_ylabel("mAP", color="tab:blue")
    right = ax.twinx()
    right.plot(n, [r["ms_per_scene"] for r in rows], "s--", color="tab:red", label="ms/scene")
    right.set_ylabel("ms / scene", color="tab:red")
    ax.set_title("Quality-latency trade-off")
    return fig


def analyze(inputs: AnalysisInputs, steps: Sequence[int] = DEFAULT_STEPS, tau: float | None = None,
            repeats: int = 3) -> AnalysisResult:
    """`flows analyze steps`: official metrics and latency for every step count."""
    if not inputs.model.field_enabled:
        raise ValueError(f"{inputs.ckpt}: the checkpoint has no displacement field (field.enabled false): "
                         "the number of steps changes nothing")
    rows = []
    for n in steps:
        if int(n) < 1:
            raise ValueError(f"--steps: every value must be >= 1, got {n}")
        rep = metrics_pass(inputs, int(n), tau, timed=True, repeats=repeats)
        avg = rep["average"]
        rows.append({"steps": int(n), "mAP": avg["mAP"], "soft_mAP": avg["soft_mAP"], "minADE": avg["minADE"],
                     "minFDE": avg["minFDE"], "MissRate": avg["MissRate"], "ms_per_scene": rep["ms_per_scene"],
                     "scenes": rep["scenes"], "targets": rep["targets"]})
    maps = [r["mAP"] for r in rows]
    data = {"kind": "steps", "inputs": describe_inputs(inputs), "rows": rows,
            "mAP_range": float(max(maps) - min(maps)),
            "timing_note": f"wall clock of FlowsModel.predict per batch, minimum over {repeats} calls; noisy on a shared machine",
            "paper_womd": PAPER}
    if rows[0]["steps"] == 1 and rows[-1]["ms_per_scene"] > 0:
        data["slowdown_last_vs_first"] = float(rows[-1]["ms_per_scene"] / max(rows[0]["ms_per_scene"], 1e-12))
    table = markdown_table(["steps", "mAP", "soft mAP", "minADE", "minFDE", "MissRate", "ms/scene"],
                           [[r["steps"], r["mAP"], r["soft_mAP"], r["minADE"], r["minFDE"], r["MissRate"], r["ms_per_scene"]]
                            for r in rows])
    table += f"\n\nmAP range over the steps: {data['mAP_range']:.4f} (paper, WOMD: 0.0017 from 1 to 16 steps)."
    return AnalysisResult("steps", data, table, figure(rows))
