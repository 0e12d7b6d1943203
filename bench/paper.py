"""Small-scale reproduction of the paper's ablations and analyses on synthetic scenes.

Trains, with one budget and the same seeds, the four ablation configs of Table 3
(configs/experiment/{gaussian_cfm, field_only, prior_only, flows_womd}.yaml, through `flows fit`),
the three anchor pairings (model.field.pairing = wta, posterior, uniform) of prior + field, and the
anchors-only diagnostic (docs/decisions.md, pairing); runs every `flows analyze` analysis on the validation
scenes; writes bench/results/paper.json, figures under bench/results/paper_figures/ and
docs/results.md (our numbers beside the paper's WOMD numbers, which are a different data set),
and checks the claims of issue 7 item 3.

    .venv/bin/python bench/paper.py                      # the full bench (about an hour on 2 free cores)
    .venv/bin/python bench/paper.py --budget-scale 0.15 --seeds 1   # a shrunk pass (minutes)
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import torch

from flows.analysis import classes, density, horizon, scale, smoothness, steps, transport
from flows.analysis.common import open_inputs
from flows.analysis.report import fmt, markdown_table, write_json, write_png, write_text
from flows.config.provenance import bench_code_state

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "bench" / "results"
DOC = REPO / "docs" / "results.md"

# Full-bench sizes (scaled by --budget-scale).
TRAIN_SCENES, VAL_SCENES, MAX_STEPS, BATCH = 600, 100, 600, 16
HEADLINE = ("gaussian_cfm", "prior_field")
# name -> (experiment config, extra overrides, role)
RUNS: dict[str, tuple[str, list[str], str]] = {
    "gaussian_cfm": ("gaussian_cfm.yaml", [], "ablation"),
    "field_only": ("field_only.yaml", [], "ablation"),
    "prior_only": ("prior_only.yaml", ["model.field.pairing=wta"], "ablation"),
    "prior_field": ("flows_womd.yaml", ["model.field.pairing=wta"], "ablation"),
    "pairing_posterior": ("flows_womd.yaml", ["model.field.pairing=posterior"], "pairing"),
    "pairing_uniform": ("flows_womd.yaml", ["model.field.pairing=uniform"], "pairing"),
    "anchors_only": ("anchors_only.yaml", [], "diagnostic"),
}
LABELS = {
    "gaussian_cfm": "Gaussian CFM (no prior, no consistency)",
    "field_only": "field only (N(0, I) start + consistency)",
    "prior_only": "prior only (prior + plain FM field)",
    "prior_field": "prior + field (FlowS, wta pairing)",
    "pairing_posterior": "prior + field, posterior pairing",
    "pairing_uniform": "prior + field, uniform pairing",
    "anchors_only": "anchors only (no field)",
}
PAPER_TABLE3 = {"gaussian_cfm": (0.4376, 0.5916), "field_only": (0.4432, 0.5850),
                "prior_only": (0.4458, 0.5823), "prior_field": (0.4508, 0.5751)}
# A small FlowS (D = 32, one layer each) so that a run takes minutes on one CPU core.
SMALL_MODEL = [
    "model.encoder.d_model=32", "model.encoder.num_layers=1", "model.encoder.num_heads=2", "model.encoder.ffn_dim=64",
    "model.encoder.num_neighbors=8", "model.encoder.memory_size=8", "model.encoder.dropout=0.0",
    "model.prior.hidden_dim=32", "model.prior.decoder_channels=16", "model.prior.dropout=0.0",
    "model.field.hidden_dim=32", "model.field.num_heads=2", "model.field.time_embed_dim=16", "model.field.num_layers=1",
    "model.scoring.hidden_dim=32", "model.scoring.num_heads=2",
    "optim.lr=1e-3", "optim.ema_decay=0.99",
]


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """Command-line flags."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--budget-scale", type=float, default=1.0, help="scales training steps and scene counts (default 1)")
    p.add_argument("--seeds", type=int, default=3, help="seeds of every ablation run (default 3)")
    p.add_argument("--pairing-seeds", type=int, default=3, help="seeds of the posterior/uniform pairing and anchors-only runs (default 3)")
    p.add_argument("--threads", type=int, default=1, help="torch threads per process (default 1: shared machine)")
    p.add_argument("--jobs", type=int, default=2, help="training runs at once, one process each (default 2: the 2 cores)")
    p.add_argument("--work", default=None, help="working directory (default: a temporary one, removed at the end)")
    p.add_argument("--keep", action="store_true", help="keep the working directory")
    p.add_argument("--only", default=None, help="comma-separated run names (default: all)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="a config override appended to every run (repeatable; a variant of the whole bench)")
    p.add_argument("--results", default=str(RESULTS / "paper.json"))
    p.add_argument("--doc", default=str(DOC))
    p.add_argument("--from-json", action="store_true",
                   help="only re-render --doc from an existing --results JSON (no training, no analyses)")
    return p.parse_args(argv)


def git_state() -> str:
    """HEAD commit, with ' (dirty)' when tracked files differ from it (the bench's code provenance)."""
    state = bench_code_state()
    return state["commit"] + ("" if state["clean"] or state["commit"] == "unknown" else " (dirty)")


def sizes(scale_: float) -> dict[str, int]:
    """Scene counts and steps of one budget scale."""
    if scale_ <= 0:
        raise SystemExit(f"--budget-scale must be > 0, got {scale_}")
    return {"train_scenes": max(32, round(TRAIN_SCENES * scale_)), "val_scenes": max(24, round(VAL_SCENES * scale_)),
            "max_steps": max(20, round(MAX_STEPS * scale_)), "batch_size": BATCH,
            "warmup_steps": max(5, round(0.05 * MAX_STEPS * scale_))}


def run_cli(args: list[str], env: dict[str, str], log: Path) -> None:
    """`python -m flows ARGS` in a fresh process; output to `log`; a failure stops the bench with the log tail."""
    with open(log, "w") as f:
        proc = subprocess.run([sys.executable, "-m", "flows", *args], cwd=REPO, env=env, stdout=f, stderr=subprocess.STDOUT)
    if proc.returncode != 0:
        tail = log.read_text()[-4000:]
        raise SystemExit(f"flows {' '.join(args[:3])} ... failed ({proc.returncode}); log {log}:\n{tail}")


def make_data(work: Path, sz: dict[str, int], env: dict[str, str]) -> Path:
    """Synthetic train/val scenes (`flows synth`, disjoint seeds) prepared with `flows prep`."""
    root = work / "data"
    for split, n, seed in (("train", sz["train_scenes"], 1), ("val", sz["val_scenes"], 2)):
        if (root / split / "manifest.json").is_file():
            continue
        raw = work / "raw" / split
        run_cli(["synth", "--out", str(raw), "--num-scenes", str(n), "--seed", str(seed)], env, work / f"synth_{split}.log")
        run_cli(["prep", "--input", str(raw / "*.tfrecord"), "--output", str(root / split), "--split", split, "--no-progress"],
                env, work / f"prep_{split}.log")
    return root


def train(name: str, seed: int, data_root: Path, work: Path, sz: dict[str, int], env: dict[str, str],
          bench_overrides: list[str] = ()) -> tuple[Path, float]:
    """`flows fit` of one run (+ the bench's `--set` overrides) -> (exported inference checkpoint, seconds)."""
    config, extra, _ = RUNS[name]
    run_dir = work / "runs" / f"{name}_s{seed}"
    ckpt = run_dir / "export" / "flows.ckpt"
    if ckpt.is_file():
        return ckpt, float("nan")
    overrides = [
        f"data.root={data_root}", f"run.dir={run_dir}", f"seed={seed}", "trainer=cpu", "logger=csv", "callbacks=minimal",
        f"data.batch_size={sz['batch_size']}", "data.eval_batch_size=32", "data.num_workers=0",
        "data.max_agents=32", "data.max_map=96", *SMALL_MODEL, f"optim.warmup_steps={sz['warmup_steps']}",
        f"trainer.max_steps={sz['max_steps']}", "trainer.max_epochs=100000", "trainer.check_val_every_n_epoch=100000",
        "trainer.log_every_n_steps=50", "callbacks.checkpoint.train_time_interval_min=0", *extra,
        *bench_overrides,
    ]
    t0 = time.perf_counter()
    run_cli(["fit", "--config", str(REPO / "configs" / "experiment" / config), *overrides], env, work / f"fit_{name}_s{seed}.log")
    if not ckpt.is_file():
        raise SystemExit(f"{name} seed {seed}: fit finished without {ckpt}")
    return ckpt, time.perf_counter() - t0


def tertile_bins(val: Path) -> tuple[tuple[int, int | None], ...]:
    """Agent-count bins at the tertiles of the validation scenes (synthetic scenes are all 'dense' by the paper's bins)."""
    from data_prep.shards import open_split

    split = open_split(val)
    counts = np.array([int(np.asarray(split[i]["history_valid"])[:, -1].sum()) for i in range(len(split))])
    a, b = (int(v) for v in np.percentile(counts, [100 / 3, 200 / 3]))
    if a < 1 or b <= a:
        return density.DEFAULT_BINS
    return ((1, a), (a + 1, b), (b + 1, None))


def analyse(ckpt: Path, val: Path, seed: int, field: bool, bins: tuple) -> dict[str, Any]:
    """Every analysis of one checkpoint on the validation scenes -> their JSON data (figures kept aside)."""
    def inputs():
        return open_inputs(ckpt, val, batch_size=32, seed=seed)

    out: dict[str, Any] = {}
    t0 = time.perf_counter()
    out["classes"] = classes.analyze(inputs()).data
    out["transport"] = transport.analyze(inputs()).data
    out["horizon"] = horizon.analyze(inputs()).data
    out["density"] = density.analyze(inputs()).data
    out["density_data_bins"] = density.analyze(inputs(), bins).data
    out["smoothness"] = smoothness.analyze(inputs()).data
    if field:
        out["steps"] = steps.analyze(inputs()).data
        out["scale"] = scale.analyze(inputs()).data
    out["analysis_seconds"] = time.perf_counter() - t0
    return out


def headline(a: dict[str, Any]) -> dict[str, Any]:
    """The one-step numbers of one run used by the tables and claims."""
    avg = next(r for r in a["classes"]["rows"] if r["type"] == "Avg")
    h = {"mAP": avg["mAP"], "minADE": avg["minADE"], "minFDE": avg["minFDE"], "MissRate": avg["MissRate"],
         "soft_mAP": avg["soft_mAP"]}
    t = a["transport"]
    h["transport_gaussian_rms"] = t["rms"]["gaussian"]["mean"]
    if "prior" in t["rms"]:
        h["transport_prior_rms"] = t["rms"]["prior"]["mean"]
        h["transport_reduction"] = t["reduction_vs_gaussian"]
        h["transport_reduction_vs_min_q"] = t["reduction_vs_gaussian_min_q"]
    if "displacement" in t["rms"]:
        h["displacement_rms"] = t["rms"]["displacement"]["mean"]
    sm = a["smoothness"]["rows"][0]
    h["roughness"], h["roughness_gt"], h["roughness_ratio"] = sm["prediction"], sm["ground_truth"], sm["ratio"]
    if "scale" in a:
        first = next(r for r in a["scale"]["rows"] if r["t"] == 0.0 and r["d"] == 1.0)
        h["cosine_t0_d1"], h["displacement_norm_ratio_t0_d1"] = first["cosine"], first["displacement_rms"] / first["target_rms"]
    if "steps" in a:
        rows = a["steps"]["rows"]
        h["steps_mAP"] = {r["steps"]: r["mAP"] for r in rows}
        h["steps_minADE"] = {r["steps"]: r["minADE"] for r in rows}
        h["steps_ms"] = {r["steps"]: r["ms_per_scene"] for r in rows}
        h["steps_mAP_range"] = a["steps"]["mAP_range"]
        h["steps_mAP_best_minus_1"] = max(r["mAP"] for r in rows) - rows[0]["mAP"]
    return h


def mean_std(values: list[float]) -> dict[str, float | int | None]:
    """mean, std (ddof 0), n of finite values."""
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=np.float64)
    if v.size == 0:
        return {"mean": None, "std": None, "n": 0}
    return {"mean": float(v.mean()), "std": float(v.std()), "n": int(v.size)}


def aggregate(per_seed: list[dict[str, Any]]) -> dict[str, Any]:
    """Mean/std over seeds of every scalar (and per-step) headline number."""
    out: dict[str, Any] = {}
    for key in per_seed[0]:
        first = per_seed[0][key]
        if isinstance(first, dict):
            out[key] = {k: mean_std([s[key][k] for s in per_seed]) for k in first}
        else:
            out[key] = mean_std([s[key] for s in per_seed])
    return out


def mean_rows(tables: list[list[dict[str, Any]]]) -> list[dict[str, Any]]:
    """Row-wise mean over seeds of analysis tables with the same rows (non-numeric cells from the first)."""
    out = []
    for i, row in enumerate(tables[0]):
        merged = {}
        for k, v in row.items():
            if isinstance(v, int) and not isinstance(v, bool):
                merged[k] = v  # counts, bin edges, horizons: the same for every seed
            elif isinstance(v, float) and k not in ("t", "d"):
                vals = [t[i].get(k) for t in tables]
                vals = [x for x in vals if x is not None]
                merged[k] = float(np.mean(vals)) if vals else None
            else:
                merged[k] = v
        out.append(merged)
    return out


def claims(agg: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """The targets of issue 17 (and the transport claim of issue 7), each with its numbers, holding or not."""
    out = []

    def m(name: str, key: str) -> float | None:
        return (agg.get(name) or {}).get(key, {}).get("mean")

    def sd(name: str, key: str) -> float:
        return float((agg.get(name) or {}).get(key, {}).get("std") or 0.0)

    for other in ("prior_only", "anchors_only"):
        if "prior_field" in agg and other in agg:
            nums, ok = {}, True
            for key, sign in (("minADE", -1.0), ("mAP", 1.0)):
                margin = sign * (m("prior_field", key) - m(other, key))  # > 0: prior + field is better
                need = max(sd("prior_field", key), sd(other, key))
                nums.update({f"prior_field_{key}": m("prior_field", key), f"{other}_{key}": m(other, key),
                             f"{key}_margin": margin, f"{key}_larger_seed_std": need})
                ok = ok and margin > need
            out.append({"claim": f"at one step, prior + field beats {other} on minADE and on mAP, each by more than the "
                                 "larger of the two seed standard deviations", "holds": bool(ok), "numbers": nums})
    if "prior_field" in agg and "steps_mAP_range" in agg["prior_field"]:
        r = m("prior_field", "steps_mAP_range")
        ade = [v["mean"] for v in agg["prior_field"]["steps_minADE"].values()]
        ade_range = (max(ade) - min(ade)) / m("prior_field", "minADE")
        out.append({"claim": "prior + field varies by at most 0.005 mAP and 2 % minADE over 1, 2, 4, 8, 16 steps",
                    "holds": bool(r <= 0.005 and ade_range <= 0.02),
                    "numbers": {"prior_field_mAP_range": r, "prior_field_minADE_relative_range": ade_range,
                                "paper_womd_mAP_range": 0.0017}})
    if "gaussian_cfm" in agg and "prior_field" in agg:
        g_ade, pf_ade = m("gaussian_cfm", "minADE"), m("prior_field", "minADE")
        rel = g_ade / pf_ade - 1.0
        out.append({"claim": "Gaussian CFM at one step is within 10 % of prior + field on minADE and below it on mAP",
                    "holds": bool(rel <= 0.10 and m("gaussian_cfm", "mAP") < m("prior_field", "mAP")),
                    "numbers": {"gaussian_cfm_minADE": g_ade, "prior_field_minADE": pf_ade, "relative_gap": rel,
                                "gaussian_cfm_mAP": m("gaussian_cfm", "mAP"), "prior_field_mAP": m("prior_field", "mAP"),
                                "paper_relative_gap": 0.5916 / 0.5751 - 1.0}})
    if "prior_field" in agg and "cosine_t0_d1" in agg["prior_field"]:
        cos = m("prior_field", "cosine_t0_d1")
        out.append({"claim": "the field's cosine to its target at (t = 0, d = 1) is at least 0.5 (paper 0.96)",
                    "holds": bool(cos >= 0.5),
                    "numbers": {"cosine": cos, "norm_ratio": m("prior_field", "displacement_norm_ratio_t0_d1")}})
    if "prior_field" in agg and "roughness_ratio" in agg["prior_field"]:
        ratio = m("prior_field", "roughness_ratio")
        out.append({"claim": "one-step outputs are no rougher than 1.5x the ground truth's mean |second difference|",
                    "holds": bool(ratio <= 1.5),
                    "numbers": {"roughness_ratio": ratio, "prediction": m("prior_field", "roughness"),
                                "ground_truth": m("prior_field", "roughness_gt")}})
    if "prior_field" in agg and "transport_reduction" in agg["prior_field"]:
        red = m("prior_field", "transport_reduction")
        out.append({"claim": "the prior cuts the mean transport distance by at least 30 % (paper 36 %)",
                    "holds": bool(red >= 0.30),
                    "numbers": {"reduction_vs_one_gaussian_draw": red,
                                "reduction_vs_best_of_Q_gaussian_draws": m("prior_field", "transport_reduction_vs_min_q"),
                                "paper_womd": 0.36}})
    return out


def pm(s: dict[str, Any] | None, digits: int = 4) -> str:
    """'mean ± std (n)'."""
    if not s or s.get("mean") is None:
        return "-"
    if s["n"] == 1:
        return f"{s['mean']:.{digits}f}"  # one seed: no spread to show
    return f"{s['mean']:.{digits}f} ± {s['std']:.{digits}f} (n={s['n']})"


def _oracle():
    """bench/oracle.py (oracle and constant-velocity reference rows), loaded by path like the tests load this file."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("bench_oracle", Path(__file__).with_name("oracle.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def write_doc(path: Path, result: dict[str, Any], figures: dict[str, Path]) -> None:
    """docs/results.md from the bench result (figures: name -> PNG path, linked relative to the doc)."""
    s, agg, per = result["settings"], result["aggregate"], result["analyses_mean"]

    def image(name: str) -> list[str]:
        if name not in figures:
            return []
        return [f"![{name}]({os.path.relpath(figures[name], path.parent)})", ""]

    shrunk = s["budget_scale"] < 1.0 or s["seeds"] < 3
    lines = ["# Results: small-scale reproduction of the paper's claims", ""]
    lines += [
        "Generated by `bench/paper.py` (do not edit by hand; rerun the bench). **Our numbers are on synthetic "
        "scenes (`flows synth`) with a small model (D = 32) trained for minutes on CPU; the paper's numbers are "
        "on the Waymo Open Motion Dataset validation set with the full model. They are different data and "
        "budgets: compare directions and ratios, not values.**", ""]
    if shrunk:
        lines += [f"> **SHRUNK RUN** (`--budget-scale {s['budget_scale']} --seeds {s['seeds']}`): "
                  f"{s['sizes']['train_scenes']} train / {s['sizes']['val_scenes']} val scenes, "
                  f"{s['sizes']['max_steps']} training steps per run, seeds {s['seed_list']}. It shows the bench "
                  "works end to end; its numbers are too small-scale and too few seeds to confirm or refute "
                  "anything. The full run (`.venv/bin/python bench/paper.py`, 3 seeds, budget scale 1) is still to be done.", ""]
    lines += [f"Settings: {json.dumps(s['sizes'])}; threads {s['threads']}; machine: {s['machine']}; "
              f"code {s['git']}; total {result['seconds_total']:.0f} s (checkpoints reused from --work are not retrained). Timings were taken on a shared, loaded machine (noisy).", ""]

    lines += ["## Claims (issue 17 targets)", ""]
    for c in result["claims"]:
        nums = ", ".join(f"{k} = {fmt(v)}" for k, v in c["numbers"].items())
        lines.append(f"- **{'holds' if c['holds'] else 'does not hold'}**: {c['claim']}. {nums}.")
    lines += ["", "If a claim fails, the first suspects are the decisions the paper leaves open (docs/decisions.md): "
              "the anchor-to-ground-truth pairing (`model.field.pairing`, see the pairing table), deterministic "
              "anchors (tau = 0, S = 1, so NMS only re-orders the 6 candidates), the per-step normalisation that "
              "defines N(0, I), and, for a shrunk run, the training budget itself.", ""]

    lines += ["## Table 3: component ablation (one step)", ""]
    rows = []
    for name in ("gaussian_cfm", "field_only", "prior_only", "prior_field"):
        if name in agg:
            p = PAPER_TABLE3[name]
            rows.append([LABELS[name], pm(agg[name]["mAP"]), pm(agg[name]["minADE"]), p[0], p[1]])
    lines += [markdown_table(["config", "mAP (ours)", "minADE (ours, m)", "mAP (paper, WOMD)", "minADE (paper, WOMD)"], rows), ""]
    lines += _oracle().doc_lines(result, LABELS)  # floor and ceiling rows (constant velocity, oracle), gaps to them

    lines += ["## Anchor pairing (prior + field) and the anchors-only diagnostic", ""]
    rows = []
    for name in ("prior_field", "pairing_posterior", "pairing_uniform", "anchors_only"):
        if name in agg:
            rows.append([LABELS[name], pm(agg[name]["mAP"]), pm(agg[name]["minADE"]), pm(agg[name]["minFDE"])])
    lines += [markdown_table(["run", "mAP", "minADE", "minFDE"], rows), ""]
    if result.get("best_pairing"):
        lines += [f"Best pairing by one-step mAP here: `{result['best_pairing']}` (a shrunk run decides nothing)." if shrunk
                  else f"Best pairing by one-step mAP: `{result['best_pairing']}`.", ""]

    lines += ["## Fig. 5: steps (mAP / minADE / ms per scene)", ""]
    rows = []
    for name in ("gaussian_cfm", "field_only", "prior_only", "prior_field"):
        if name in agg and "steps_mAP" in agg[name]:
            a = agg[name]
            for n in sorted(a["steps_mAP"], key=int):
                rows.append([LABELS[name], n, pm(a["steps_mAP"][n]), pm(a["steps_minADE"][n]), pm(a["steps_ms"][n], 2)])
    lines += [markdown_table(["config", "steps", "mAP", "minADE", "ms/scene"], rows), "",
              "Paper (WOMD): mAP varies by 0.0017 from 1 to 16 steps, latency 3 -> 28.7 ms/agent (9.5x).", ""]
    lines += image("steps")

    lines += ["## Smoothness: mean |second difference| of the one-step outputs (m per step squared, 10 Hz)", ""]
    rows = []
    for name in RUNS:
        if name in agg and "roughness" in agg[name]:
            a = agg[name]
            rows.append([LABELS[name], pm(a["roughness"], 4), pm(a["roughness_gt"], 4), pm(a["roughness_ratio"], 3)])
    lines += [markdown_table(["run", "predictions (6 modes)", "ground truth", "ratio"], rows), "",
              "Definitions: `src/flows/analysis/smoothness.py` (`flows analyze smoothness`).", ""]

    lines += ["## Fig. 4: transport distance and one-step displacement (normalised space, rms per coordinate)", ""]
    rows = []
    for name in ("gaussian_cfm", "field_only", "prior_only", "prior_field"):
        if name in agg:
            a = agg[name]
            rows.append([LABELS[name], pm(a.get("transport_prior_rms"), 3), pm(a["transport_gaussian_rms"], 3),
                         pm(a.get("transport_reduction"), 3), pm(a.get("displacement_rms"), 3)])
    lines += [markdown_table(["config", "min_k |Y - A_k|", "|Y - Z|", "reduction", "|s_psi(X0,0,1)|"], rows), "",
              "Paper (WOMD): prior 0.78 vs Gaussian 1.23 (36 % reduction); one-step displacement 1.10 (prior + field) "
              "vs 1.72 (field only from N(0, I)). The paper does not state its norm's scale; ours is the eq. 5 l2 "
              "divided by sqrt(2T) (the ratio does not depend on it).", ""]
    lines += image("transport")

    if "prior_field" in per and "scale" in per["prior_field"]:
        lines += ["## Table 5: scale-aware displacement (prior + field, mean over seeds; rms units)", ""]
        paper = {(r[0], r[1]): r for r in scale.PAPER}
        rows = []
        for r in per["prior_field"]["scale"]:
            p = paper.get((r["t"], r["d"]), (None,) * 6)
            rows.append([f"{r['t']:.2f}", f"{r['d']:.2f}", r["displacement_rms"], r["target_rms"], r["cosine"], r["l2_rms"],
                         p[2], p[3], p[4], p[5]])
        lines += [markdown_table(["t", "d", "|d s|", "|tgt|", "cos", "l2", "paper |s|", "paper |tgt|", "paper cos", "paper l2"],
                                 rows, digits=3), "", "Definitions: `src/flows/analysis/scale.py` (target = d (Y - A) "
                                 "= Y - X_t for t + d = 1; l2 = endpoint error).", ""]
    for name in ("prior_field",):
        if name in per:
            lines += ["## Table 6: per-horizon error (prior + field, best mode by 8 s ADE, metres)", ""]
            paper = {r[0]: r for r in horizon.PAPER}
            rows = [[f"{r['horizon_s']} s", r["mean"], r["median"], r["p95"], r["p99"], r["cum_ade"],
                     *paper.get(r["horizon_s"], (None,) * 6)[1:]] for r in per[name]["horizon"]]
            lines += [markdown_table(["horizon", "mean", "median", "95th", "99th", "cum ADE",
                                      "paper mean", "paper median", "paper 95th", "paper 99th", "paper cum ADE"], rows, digits=3), ""]
    if "prior_field" in per and "gaussian_cfm" in per:
        lines += ["## Table 4: error by scene density (agents valid now; official minADE / minFDE, metres)", ""]
        for key, title in (("density", "paper bins"), ("density_data_bins", "bins at the tertiles of our scenes")):
            rows = []
            for a, b in zip(per["prior_field"][key], per["gaussian_cfm"][key], strict=True):
                rows.append([a["bin"], a.get("minADE"), b.get("minADE"), a.get("minFDE"), b.get("minFDE"), a["targets"], a["scenes"]])
            lines += [f"{title}:", "", markdown_table(["agents", "minADE prior+DF", "minADE Gauss.", "minFDE prior+DF",
                                                        "minFDE Gauss.", "targets", "scenes"], rows, digits=3), ""]
        lines += ["Paper (WOMD, targets per bin 532 / 1,371 / 190,269): minADE 0.943 / 0.843 / 0.734 (prior+DF) vs "
                  "0.983 / 0.894 / 0.756 (Gauss.).", ""]
    if "prior_field" in per:
        lines += ["## Table 1: per class (prior + field, one step)", ""]
        rows = [[r["type"], r["mAP"], r["minADE"], r["agents"],
                 *(classes.PAPER.get(r["type"], (None, None)))] for r in per["prior_field"]["classes"]]
        lines += [markdown_table(["type", "mAP", "minADE", "agents", "paper mAP (single)", "paper minADE (single)"], rows), ""]
    write_text(path, "\n".join(lines) + "\n")


def main(argv: list[str] | None = None) -> int:
    """Run the bench."""
    args = parse_args(argv)
    if args.from_json:
        result = json.loads(Path(args.results).read_text())
        fig_dir = Path(args.results).parent / "paper_figures"
        figures = {k: fig_dir / f"{k}_prior_field.png" for k in ("transport", "steps") if (fig_dir / f"{k}_prior_field.png").is_file()}
        write_doc(Path(args.doc), result, figures)
        print(f"wrote {args.doc} from {args.results}")
        return 0
    t_start = time.perf_counter()
    code = git_state()  # the code every fit below runs (each fit is a fresh process on this tree)
    torch.set_num_threads(args.threads)
    sz = sizes(args.budget_scale)
    names = list(RUNS) if args.only is None else [n.strip() for n in args.only.split(",")]
    unknown = set(names) - set(RUNS)
    if unknown:
        raise SystemExit(f"--only: unknown runs {sorted(unknown)} (known: {', '.join(RUNS)})")
    env = {**os.environ, "OMP_NUM_THREADS": str(args.threads), "WANDB_MODE": "offline"}
    env.pop("FLOWS_RUN_TIMESTAMP", None)
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="flows_paper_"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        data_root = make_data(work, sz, env)
        references = _oracle().reference_rows(work / "raw" / "val", work)  # oracle + constant velocity on the val scenes
        bins = tertile_bins(data_root / "val")
        per_run: dict[str, list[dict[str, Any]]] = {}
        ckpts: dict[str, Path] = {}
        jobs = [(name, seed) for name in names
                for seed in range(args.seeds if RUNS[name][2] == "ablation" else args.pairing_seeds)]
        # Fits are independent processes of `threads` threads each: `--jobs` of them run at once.
        with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
            fitted = dict(zip(jobs, pool.map(lambda j: train(j[0], j[1], data_root, work, sz, env, args.overrides), jobs), strict=True))
        for name, seed in jobs:
            ckpt, fit_s = fitted[(name, seed)]
            ckpts.setdefault(name, ckpt)
            field = open_inputs(ckpt, data_root / "val").model.field_enabled
            a = analyse(ckpt, data_root / "val", seed, field, bins)
            per_run.setdefault(name, []).append({"seed": seed, "fit_seconds": fit_s, "analyses": a})
            h = headline(a)
            print(f"{name} seed {seed}: mAP {h['mAP']:.4f} minADE {h['minADE']:.3f} "
                  f"(fit {fit_s:.0f} s, analyses {a['analysis_seconds']:.0f} s)", flush=True)
        agg = {n: aggregate([headline(r["analyses"]) for r in runs]) for n, runs in per_run.items()}
        per_mean: dict[str, dict[str, Any]] = {}
        for n, runs in per_run.items():
            per_mean[n] = {k: mean_rows([r["analyses"][k]["rows"] for r in runs])
                           for k in ("classes", "horizon", "density", "density_data_bins", "steps", "scale", "smoothness")
                           if k in runs[0]["analyses"]}
        pair = {k: agg[n]["mAP"]["mean"] for k, n in (("wta", "prior_field"), ("posterior", "pairing_posterior"),
                                                       ("uniform", "pairing_uniform")) if n in agg}
        # figures of the first seed: Fig. 4 (prior + field vs field only) and Fig. 5 (prior + field)
        fig_dir = Path(args.results).parent / "paper_figures"
        figures: dict[str, Path] = {}
        if "prior_field" in ckpts:
            ref = open_inputs(ckpts["field_only"], data_root / "val", batch_size=32) if "field_only" in ckpts else None
            fig = transport.analyze(open_inputs(ckpts["prior_field"], data_root / "val", batch_size=32), reference=ref,
                                     labels=("prior + field", "field only, N(0, I) start")).figure
            figures["transport"] = write_png(fig_dir / "transport_prior_field.png", fig)
            figures["steps"] = write_png(fig_dir / "steps_prior_field.png",
                                         steps.analyze(open_inputs(ckpts["prior_field"], data_root / "val", batch_size=32)).figure)
        result = {
            "bench": "paper",
            "shrunk": bool(args.budget_scale < 1.0 or args.seeds < 3),
            "settings": {"budget_scale": args.budget_scale, "seeds": args.seeds, "pairing_seeds": args.pairing_seeds,
                         "seed_list": list(range(args.seeds)), "sizes": sz, "threads": args.threads, "jobs": args.jobs,
                         "model_overrides": SMALL_MODEL, "overrides": args.overrides, "runs": {n: RUNS[n] for n in names},
                         "machine": f"{platform.machine()} {os.cpu_count()} cpus (shared, loaded)",
                         "git": code, "tree_clean": not code.endswith("(dirty)") and code != "unknown",
                         "git_at_end": git_state(),
                         "data": "synthetic scenes (flows synth seeds 1 train / 2 val), flows prep"},
            "claims": claims(agg),
            "references": references,
            "best_pairing": max(pair, key=pair.get) if pair else None,
            "pairing_mAP": pair,
            "aggregate": agg,
            "analyses_mean": per_mean,
            "per_run": per_run,
            "paper_womd": {"table3": PAPER_TABLE3, "transport": transport.PAPER, "steps": steps.PAPER,
                           "scale": scale.PAPER, "horizon": horizon.PAPER, "density": density.PAPER,
                           "classes": classes.PAPER},
            "seconds_total": time.perf_counter() - t_start,
        }
        write_json(args.results, result)
        write_doc(Path(args.doc), result, figures)
        for c in result["claims"]:
            print(f"[{'holds' if c['holds'] else 'FAILS'}] {c['claim']}: {c['numbers']}")
        print(f"wrote {args.results} and {args.doc} ({result['seconds_total']:.0f} s)")
    finally:
        if not args.work and not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
