"""`flows report`: one static HTML page of a checkpoint on a split (DIR/index.html, DIR/images/, DIR/report.json).

Sections: the official metrics by object type and horizon (one predict pass at the checkpoint's
inference settings, which also ranks every scene for the gallery), the per-class table, the
quality-latency sweep over inference steps (`flows analyze steps`), and a gallery of the worst
scenes (largest mean minFDE over their targets) and of a seeded random sample.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from flows.analysis import classes, steps
from flows.analysis.common import AnalysisInputs, describe_inputs
from flows.analysis.html_page import definitions, figure, page, paragraph, section, table
from flows.analysis.predictions import gt_present, predicted_batches
from flows.analysis.report import write_json, write_png, write_text
from flows.metrics import config as C
from flows.metrics.ground_truth import from_batch as metric_ground_truth
from flows.metrics.motion_metrics import MotionMetrics
from flows.metrics.report import METRIC_NAMES
from flows.model.frames import predictions_in_scene_frame
from flows.plotting.gallery import Entry, Selection, write_scene_png
from flows.plotting.view import from_batch

IMAGES = "images"


def metrics_and_gallery(inputs: AnalysisInputs, selection: Selection, tau: float | None = None) -> dict[str, Any]:
    """Official metrics of one predict pass (the checkpoint's steps), every scene offered to `selection`."""
    metric = MotionMetrics().to(inputs.device)
    scenes = targets = 0
    for batch, out, _ in predicted_batches(inputs, None, tau):
        gt_present(batch)
        trajectory, score = predictions_in_scene_frame(out, batch)
        if trajectory.shape[0]:
            metric.update(trajectory, score, metric_ground_truth(batch))
        for b in range(int(batch["target_mask"].shape[0])):
            if selection.wants(str(batch["scenario_id"][b])):
                selection.offer(from_batch(batch, out, b))
        scenes += int(batch["target_mask"].shape[0])
        targets += int(trajectory.shape[0])
    if targets == 0:
        raise ValueError(f"{inputs.data}: no valid targets to evaluate")
    report = metric.compute()
    report.update(scenes=scenes, targets=targets)
    return report


def breakdown_rows(report: dict[str, Any]) -> list[list[Any]]:
    """Rows (type, horizon, metrics..., agents) of every breakdown the split has."""
    rows = []
    for t, type_name in enumerate(C.OBJECT_TYPE_NAMES):
        for s, horizon in enumerate(C.HORIZON_NAMES):
            entry = report["breakdowns"].get(C.breakdown_name(t, s))
            if entry is not None:
                rows.append([type_name, horizon, *(entry[m] for m in METRIC_NAMES), entry["counts"]["agents"]])
    return rows


def _gallery_html(title: str, entries: Sequence[Entry], note: str) -> str:
    figs = [figure(f"{IMAGES}/{e.file}", f"{e.scenario_id}: {e.targets} targets, mean minADE {e.minADE:.2f} m, "
                   f"mean minFDE {e.minFDE:.2f} m") for e in entries]
    return f"<h3>{title}</h3>" + paragraph(note, note=True) + "".join(figs)


def build_report(inputs: AnalysisInputs, out_dir: str | os.PathLike, step_counts: Sequence[int] = (1, 2, 4, 8),
                 worst_k: int = 6, random_k: int = 6, tau: float | None = None, repeats: int = 3,
                 seed: int = 0, track: Callable[[Iterable, str], Iterable] | None = None) -> dict[str, Path]:
    """Evaluate, sweep the steps, draw the gallery; write OUT/index.html, OUT/images/*.png, OUT/report.json.

    `track(items, what)` may wrap the gallery's drawing loop to show progress (the loader's passes show their own)."""
    out = Path(out_dir)
    images = out / IMAGES
    images.mkdir(parents=True, exist_ok=True)
    started = time.time()
    selection = Selection(worst_k=worst_k, random_k=random_k, rank_by="minFDE", seed=seed)
    report = metrics_and_gallery(inputs, selection, tau)
    class_rows = classes.class_rows(report)
    sweep = steps.analyze(inputs, step_counts, tau, repeats) if inputs.model.field_enabled else None
    # a scene both among the worst and in the sample gets an image in each group (its own file name there)
    groups = {group: [replace(e, file=f"{group}_{i:02d}_{e.scenario_id}.png") for i, e in enumerate(entries, start=1)]
              for group, entries in selection.groups().items()}
    todo = [(group, i, entry) for group, entries in groups.items() for i, entry in enumerate(entries, start=1)]
    for group, i, entry in (track or (lambda items, _what: items))(todo, "report: drawing the gallery"):
        write_scene_png(entry, images / entry.file, title=f"{group} #{i}: scenario {entry.scenario_id}")
    if sweep is not None:
        write_png(images / "steps.png", sweep.figure)
    about = describe_inputs(inputs)
    provenance = (inputs.predictor.config or {}).get("provenance") or {}
    metrics = ("mAP", "soft_mAP", "minADE", "minFDE", "MissRate", "OverlapRate")
    sections = [
        ("about", "Checkpoint and split", definitions([
            ("checkpoint", inputs.ckpt), ("split", inputs.data), ("scenes", report["scenes"]), ("targets", report["targets"]),
            ("inference", about["inference"]), ("device", about["device"]),
            ("trained at commit", f"{provenance.get('git_commit') or 'unknown'}"
                                  f"{' (dirty)' if provenance.get('git_dirty') else ''}"),
            ("written", time.strftime("%Y-%m-%d %H:%M:%S"))])),
        ("metrics", "Metrics by type and horizon",
         table(["", *metrics], [["average", *(report["average"][m] for m in metrics)]], "Average (official)", "average"),
         table(["type", "horizon", *METRIC_NAMES, "agents"], breakdown_rows(report), "Every breakdown", "breakdowns"),
         table(["horizon", *METRIC_NAMES], [[h, *(e[m] for m in METRIC_NAMES)] for h, e in report["by_horizon"].items()],
               "By horizon (mean over the types)", "by-horizon"),
         paragraph("Official WOMD metrics (flows validate); averages are unweighted means over the breakdowns present.",
                   note=True)),
        ("classes", "Per class", table(["type", "mAP", "minADE", "soft mAP", "minFDE", "MissRate", "agents"],
                                       [[r["type"], r["mAP"], r["minADE"], r["soft_mAP"], r["minFDE"], r["MissRate"], r["agents"]]
                                        for r in class_rows], "Per object type (paper Table 1)", "classes")),
    ]
    if sweep is not None:
        rows = sweep.data["rows"]
        sections.append(("steps", "Inference steps and latency", table(
            ["steps", "mAP", "soft mAP", "minADE", "minFDE", "MissRate", "ms / scene"],
            [[r["steps"], r["mAP"], r["soft_mAP"], r["minADE"], r["minFDE"], r["MissRate"], r["ms_per_scene"]] for r in rows],
            "Quality against the number of inference steps", "steps"),
            figure(f"{IMAGES}/steps.png", "mAP (left axis) and ms per scene (right axis) against the inference steps"),
            paragraph(sweep.data["timing_note"], note=True)))
    else:
        sections.append(("steps", "Inference steps and latency",
                         paragraph("The checkpoint has no displacement field: the number of steps changes nothing.")))
    gallery = []
    if "worst" in groups:
        gallery.append(_gallery_html("Worst scenes", groups["worst"], "largest mean minFDE over the scene's targets first"))
    if "random" in groups:
        gallery.append(_gallery_html("Random scenes", groups["random"], f"a uniform sample of the split (seed {seed})"))
    sections.append(("gallery", "Gallery", *(gallery or [paragraph("No scene with ground truth to show.")])))
    title = f"FlowS report: {Path(inputs.ckpt).name} on {Path(inputs.data).name}"
    data = {"inputs": about, "provenance": provenance, "metrics": {k: report[k] for k in ("average", "by_object_type",
            "by_horizon", "breakdowns", "scenes", "targets")}, "classes": class_rows,
            "steps": sweep.data["rows"] if sweep is not None else None,
            "gallery": {g: [e.record() for e in entries] for g, entries in groups.items()},
            "seconds": time.time() - started}
    return {"html": write_text(out / "index.html", page(title, [(a, t, section(a, t, *parts)) for a, t, *parts in sections])),
            "json": write_json(out / "report.json", data)}
