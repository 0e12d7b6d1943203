"""Per-class results (paper Table 1): the official WOMD metrics by object type and their average."""

from __future__ import annotations

from typing import Any

from flows.analysis.common import AnalysisInputs, AnalysisResult, describe_inputs
from flows.analysis.predictions import metrics_pass
from flows.analysis.report import markdown_table

METRICS = ("mAP", "soft_mAP", "minADE", "minFDE", "MissRate", "OverlapRate")
PAPER = {"VEHICLE": (0.4756, 0.6707), "PEDESTRIAN": (0.4808, 0.3551), "CYCLIST": (0.3993, 0.6969), "Avg": (0.4508, 0.5751)}


def class_rows(rep: dict[str, Any]) -> list[dict[str, Any]]:
    """One row per object type of a metrics report (type, agents, METRICS), then the average ('Avg')."""
    rows: list[dict[str, Any]] = []
    for name, entry in rep["by_object_type"].items():
        agents = [v["counts"]["agents"] for k, v in rep["breakdowns"].items() if k.startswith(name + "_")]
        rows.append({"type": name.removeprefix("TYPE_"), "agents": agents[0] if agents else 0,
                     **{m: entry[m] for m in METRICS}})
    rows.append({"type": "Avg", "agents": sum(r["agents"] for r in rows), **{m: rep["average"][m] for m in METRICS}})
    return rows


def analyze(inputs: AnalysisInputs, steps: int | None = None, tau: float | None = None) -> AnalysisResult:
    """`flows analyze classes`: mAP, minADE (and the other official metrics) per object type."""
    rep = metrics_pass(inputs, steps, tau)
    rows = class_rows(rep)
    data = {"kind": "classes", "inputs": describe_inputs(inputs), "rows": rows,
            "average_rule": "unweighted mean over the existing type x horizon breakdowns (official)",
            "paper_womd_single": {k: {"mAP": v[0], "minADE": v[1]} for k, v in PAPER.items()}}
    table = markdown_table(["type", "mAP", "minADE", "soft mAP", "minFDE", "MissRate", "agents"],
                           [[r["type"], r["mAP"], r["minADE"], r["soft_mAP"], r["minFDE"], r["MissRate"], r["agents"]]
                            for r in rows])
    return AnalysisResult("classes", data, table)
