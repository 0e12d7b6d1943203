"""`flows compare`: best validation metrics, config differences, wall time and steps of several runs, and their curves."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from flows.analysis.report import fmt, markdown_table, new_figure, write_json, write_png, write_text
from flows.analysis.runs import LOSS_KEY, WALL_KEY, Run, config_diff, expand_run_dirs, read_run

CURVES = (("val/mAP", "validation mAP"), (LOSS_KEY, "training loss (loss/total)"))


def _short(value: Any) -> str:
    text = str(value)
    return text if len(text) <= 40 else text[:37] + "..."


def summarize(runs: Sequence[Run], labels: Sequence[str]) -> dict[str, Any]:
    """compare.json: one entry per run (best metrics, steps, wall time, differences from the first run's config)."""
    entries = []
    for i, (run, label) in enumerate(zip(runs, labels, strict=True)):
        diff = config_diff(runs[0].config, run.config)
        entries.append({"index": i, "label": label, "dir": str(run.dir), "steps": run.steps,
                        "wall_s": run.last(WALL_KEY), "final_loss": run.last(LOSS_KEY), "best": run.best(),
                        "config_diff": {k: {"first": a, "this": b} for k, (a, b) in diff.items()}})
    return {"first": str(runs[0].dir), "runs": entries}


def markdown(summary: dict[str, Any]) -> str:
    """compare.md: the table of runs, then each run's config differences from the first."""
    metrics = ("val/mAP", "val/soft_mAP", "val/minADE", "val/minFDE", "val/MissRate")
    rows = []
    for e in summary["runs"]:
        best = e["best"] or {}
        wall = e["wall_s"]
        rows.append([e["index"], e["label"], e["steps"], "-" if wall is None else f"{wall:.1f}",
                     f"{best['monitor']} ({best['mode']})" if best else "-", best.get("step"),
                     *[(best.get("metrics") or {}).get(m) for m in metrics], e["final_loss"]])
    lines = ["# Run comparison", "",
             markdown_table(["#", "run", "steps", "wall s", "best by", "best step", *metrics, "final loss"], rows), "",
             f"## Config differences from run 0 ({summary['first']})", ""]
    for e in summary["runs"][1:]:
        diff = e["config_diff"]
        lines.append(f"- run {e['index']} ({e['label']}): " + (
            "; ".join(f"`{k}`: {_short(v['first'])} -> {_short(v['this'])}" for k, v in diff.items()) or "same config"))
    if len(summary["runs"]) == 1:
        lines.append("(one run)")
    lines.append("")
    lines.append("Metrics are those logged at the step of the best monitored value; wall s is the training wall "
                 f"time ({WALL_KEY}, every launch of the run summed); - where a run never logged the value.")
    return "\n".join(lines) + "\n"


def curves_figure(runs: Sequence[Run], labels: Sequence[str]):
    """curves.png: validation mAP and the training loss against the step, one line per run."""
    fig, axes = new_figure(len(CURVES), width=6.0, height=4.2)
    for ax, (key, title) in zip(axes, CURVES, strict=True):
        for run, label in zip(runs, labels, strict=True):
            s = run.series.get(key) or {}
            if s:
                steps = sorted(s)
                ax.plot(steps, [s[k] for k in steps], marker="o" if key.startswith("val/") else None, ms=3,
                        lw=1.4, label=label)
        ax.set_title(title)
        ax.set_xlabel("optimizer step")
        ax.set_ylabel(key)
        ax.grid(alpha=0.3)
        if ax.lines:
            ax.legend(fontsize=7)
        else:
            ax.text(0.5, 0.5, f"no run logged {key}", ha="center", va="center", transform=ax.transAxes)
    fig.tight_layout()
    return fig


def compare(paths: Sequence[str | os.PathLike], out_dir: str | os.PathLike) -> dict[str, Path]:
    """Write OUT/compare.md, OUT/compare.json and OUT/curves.png for the runs (a sweep directory: its runs)."""
    found = expand_run_dirs(list(paths))
    runs = [read_run(d) for d, _ in found]
    labels = [label or fmt(str(d)) for d, label in found]
    summary = summarize(runs, labels)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    return {"markdown": write_text(out / "compare.md", markdown(summary)),
            "json": write_json(out / "compare.json", summary),
            "curves": write_png(out / "curves.png", curves_figure(runs, labels))}
