"""The synthetic benchmark's ceiling and floor: the oracle (`flows synth oracle`) and constant velocity.

Run: .venv/bin/python bench/oracle.py [--scenes N] [--samples 16 64]. Writes bench/results/oracle.json and
prints it: seconds per scene of the oracle at each M, and its metrics (`flows metrics`: minADE, minFDE,
MissRate, mAP, soft mAP; per-horizon min-of-6 error at 1, 3, 5, 8 s) at each M, beside constant velocity,
on validation-style scenes of `flows synth` (seed 2, as bench/paper.py's validation split).

bench/paper.py calls `reference_rows` (the oracle and constant-velocity rows of its tables) and
`doc_lines` (their section of docs/results.md, with each model's gap to the ceiling).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from flows.config.provenance import bench_code_state
from flows.io.atomic import atomic_write_text

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "bench" / "results" / "oracle.json"
HORIZONS = (1, 3, 5, 8)
METRICS = ("minADE", "minFDE", "MissRate", "mAP", "soft_mAP")
TYPE_NAMES = {1: "VEHICLE", 2: "PEDESTRIAN", 3: "CYCLIST"}


def git_commit() -> dict[str, Any]:
    """HEAD commit and whether tracked files (results files aside) are unchanged from it."""
    return bench_code_state()


def horizon_rows(files: list[str], pred: dict) -> list[dict[str, Any]]:
    """Per-horizon error of the best mode by 8 s ADE (as `flows analyze horizon`, Table 6) of global-frame predictions."""
    from flows.analysis.horizon import horizon_errors
    from flows.metrics.evaluate import PredictionMatcher, iter_scenario_protos
    from flows.metrics.ground_truth import from_scenarios

    gt = from_scenarios(list(iter_scenario_protos(files)), official_float32=False)
    matcher = PredictionMatcher(pred)
    rows = matcher.rows(gt)
    matcher.check()
    traj = torch.from_numpy(np.asarray(pred["trajectory"], dtype=np.float64)[rows])
    per = horizon_errors(traj, gt.states[:, 1:, :2], gt.valid[:, 1:], HORIZONS)
    out = []
    for h, v in per.items():
        fde = v["fde"].numpy()
        out.append({"horizon_s": h, "mean": float(fde.mean()), "median": float(np.median(fde)),
                    "p95": float(np.percentile(fde, 95)), "p99": float(np.percentile(fde, 99)),
                    "cum_ade": float(v["cum_ade"].mean()), "min_ade_h": float(v["min_ade"].mean()), "targets": len(fde)})
    return out


def score(files: list[str], npz: Path) -> dict[str, Any]:
    """`flows metrics` of a predictions file (average, per type, per horizon) and the Table 6 horizon rows."""
    from flows.cli import main
    from flows.io.predictions import read_predictions

    report_path = npz.with_suffix(".metrics.json")
    if main(["metrics", "--scenarios", *files, "--predictions", str(npz), "--json", str(report_path)]) != 0:
        raise SystemExit(f"flows metrics failed on {npz}")
    rep = json.loads(report_path.read_text())
    return {"average": {m: rep["average"][m] for m in METRICS},
            "by_object_type": {k.removeprefix("TYPE_"): {m: v[m] for m in METRICS} for k, v in rep["by_object_type"].items()},
            "by_horizon": {k: {m: v[m] for m in METRICS} for k, v in rep["by_horizon"].items()},
            "horizon": horizon_rows(files, read_predictions(npz))}


def oracle_row(files: list[str], work: Path, samples: int, seed: int = 0, workers: int = 1) -> dict[str, Any]:
    """The oracle at M = samples: `flows synth oracle` then `flows metrics`, its spread and seconds per scene."""
    from flows.cli import main

    npz = work / f"oracle_m{samples}.npz"
    report = work / f"oracle_m{samples}.json"
    t0 = time.perf_counter()
    rc = main(["synth", "oracle", "--scenarios", *files, "--samples", str(samples), "--seed", str(seed),
               "--workers", str(workers), "--out", str(npz), "--report", str(report), "--no-progress"])
    if rc != 0:
        raise SystemExit(f"flows synth oracle failed ({rc})")
    seconds = time.perf_counter() - t0
    rep = json.loads(report.read_text())
    return {"samples": samples, "seconds_per_scene": seconds / rep["scenes"], "scenes": rep["scenes"],
            "targets": rep["targets"], "spread_8s_m": rep["spread_8s_m"], "spread_8s_m_by_type": rep["spread_8s_m_by_type"],
            "rejected_samples": rep["rejected"], "fallback_samples": rep["fallback"], **score(files, npz)}


def constant_velocity_row(files: list[str], work: Path) -> dict[str, Any]:
    """Constant velocity (flows.demo's baseline) on the same scenes, scored with `flows metrics`."""
    from flows.demo import constant_velocity_predictions
    from flows.io.predictions import write_predictions

    npz = work / "constant_velocity.npz"
    write_predictions(npz, **constant_velocity_predictions(files))
    return score(files, npz)


def reference_rows(raw_val: Path, work: Path, samples: int = 64) -> dict[str, Any]:
    """bench/paper.py's reference rows on its raw validation TFRecords: oracle (M = samples) and constant velocity."""
    files = sorted(str(p) for p in Path(raw_val).glob("*.tfrecord"))
    if not files:
        raise SystemExit(f"{raw_val}: no TFRecord files for the oracle")
    out = Path(work) / "references"
    out.mkdir(parents=True, exist_ok=True)
    # Reused from --work like the bench's checkpoints when the same scenes and M made them (the oracle is deterministic).
    cache = out / "reference_rows.json"
    key = {"files": [(Path(f).name, Path(f).stat().st_size) for f in files], "samples": samples}
    if cache.is_file():
        cached = json.loads(cache.read_text())
        if cached.get("key") == json.loads(json.dumps(key)):
            return cached["rows"]
    rows = {"oracle": oracle_row(files, out, samples), "constant_velocity": constant_velocity_row(files, out)}
    atomic_write_text(cache, json.dumps({"key": key, "rows": rows}))
    return rows


def _f(v: float | None, digits: int = 4) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def doc_lines(result: dict[str, Any], labels: dict[str, str] | None = None) -> list[str]:
    """docs/results.md section: the oracle (ceiling) and constant-velocity (floor) rows, every model's gap to the ceiling."""
    refs = result.get("references")
    if not refs:
        return []
    o, cv = refs["oracle"], refs["constant_velocity"]
    labels = labels or {}
    lines = ["## Floor and ceiling: constant velocity and the oracle", "",
             f"The oracle (`flows synth oracle`, M = {o['samples']} re-simulations per scene) knows what the simulator "
             "knows and re-draws only the choices a 1.1 s history cannot reveal: the best any predictor can score on "
             "these scenes (up to its 6-mode choice). Constant velocity is the floor. Same validation scenes, same "
             "`flows metrics`.", ""]
    head = ["predictor", *METRICS]
    rows = [[name, *(_f(r["average"][m]) for m in METRICS)] for name, r in (("constant velocity (floor)", cv),
                                                                               ("oracle (ceiling)", o))]
    lines += [_table(head, rows), ""]
    lines += ["Per horizon (best mode by 8 s ADE, metres; Table 6's columns):", ""]
    rows = []
    for name, r in (("constant velocity", cv), ("oracle", o)):
        for h in r["horizon"]:
            rows.append([name, f"{h['horizon_s']} s", _f(h["mean"], 3), _f(h["median"], 3), _f(h["p95"], 3),
                         _f(h["p99"], 3), _f(h["cum_ade"], 3), _f(h["min_ade_h"], 3)])
    lines += [_table(["predictor", "horizon", "mean", "median", "95th", "99th", "cum ADE", "minADE@h"], rows), ""]
    lines += ["Per class (Table 1's columns):", ""]
    rows = []
    for name, r in (("constant velocity", cv), ("oracle", o)):
        for t, v in r["by_object_type"].items():
            rows.append([name, t, _f(v["mAP"]), _f(v["minADE"]), _f(v["minFDE"]), _f(v["MissRate"])])
    lines += [_table(["predictor", "type", "mAP", "minADE", "minFDE", "MissRate"], rows), ""]
    spread_t = ", ".join(f"{k} {v:.3f} m" for k, v in o["spread_8s_m_by_type"].items())
    lines += [f"Spread of the oracle's futures (mean distance at 8 s of the M futures to their nearest chosen "
              f"trajectory): {o['spread_8s_m']:.3f} m ({spread_t}): the part of the future that no 6-mode predictor "
              f"can know. Oracle: {o['seconds_per_scene']:.2f} s per scene.", ""]
    agg = result.get("aggregate", {})
    if agg:
        rows = []
        for name, a in agg.items():
            m, d = a.get("mAP", {}).get("mean"), a.get("minADE", {}).get("mean")
            if m is None or d is None:
                continue
            rows.append([labels.get(name, name), _f(m), _f(o["average"]["mAP"] - m), _f(d, 3), _f(d - o["average"]["minADE"], 3)])
        lines += ["Each run's gap to the ceiling (mean over seeds):", "",
                  _table(["run", "mAP", "mAP below oracle", "minADE", "minADE above oracle"], rows), ""]
    return lines


def _table(head: list[str], rows: list[list[str]]) -> str:
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    """Run the bench: oracle at each M and constant velocity on the same scenes."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenes", type=int, default=32, help="validation scenes (default 32)")
    p.add_argument("--samples", type=int, nargs="+", default=[16, 64], help="oracle M values (default 16 64)")
    p.add_argument("--val-seed", type=int, default=2, help="flows synth seed of the scenes (default 2, as bench/paper.py)")
    p.add_argument("--seed", type=int, default=0, help="the oracle's seed (default 0)")
    p.add_argument("--out", default=str(RESULTS))
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    from data_prep.synth.generate import write_synth

    with tempfile.TemporaryDirectory(prefix="flows_oracle_") as tmp:
        work = Path(tmp)
        files = [str(f) for f in write_synth(work / "val", args.scenes, args.val_seed)]
        rows = {f"M={m}": oracle_row(files, work, m, args.seed) for m in args.samples}
        cv = constant_velocity_row(files, work)
    ms = [f"M={m}" for m in args.samples]
    change = {k: rows[ms[-1]]["average"][k] - rows[ms[0]]["average"][k] for k in METRICS} if len(ms) > 1 else {}
    result = {"bench": "oracle", **git_commit(),
              "machine": f"{platform.machine()} {os.cpu_count()} cpu(s), shared with other jobs (timings noisy), 1 thread",
              "scenes": args.scenes, "val_seed": args.val_seed, "oracle_seed": args.seed, "oracle": rows,
              "constant_velocity": cv, f"change_{ms[0]}_to_{ms[-1]}": change}
    atomic_write_text(args.out, json.dumps(result, indent=1))
    print(json.dumps({k: v for k, v in result.items() if k not in ("oracle", "constant_velocity")}, indent=1))
    for name, r in [*rows.items(), ("constant velocity", cv)]:
        extra = f", {r['seconds_per_scene']:.2f} s/scene, spread {r['spread_8s_m']:.3f} m" if "samples" in r else ""
        print(f"{name:>18}: " + ", ".join(f"{m} {r['average'][m]:.4f}" for m in METRICS) + extra)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
