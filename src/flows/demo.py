"""`python -m flows.demo --out runs/demo`: synthesise scenes, prep, train the demo config, validate,
compare with a constant-velocity baseline on the same validation scenes, write summary.json.

Sizes are flags, each with an environment override so a test can run a shrunk demo end to end:
--num-train (FLOWS_DEMO_NUM_TRAIN), --num-val (FLOWS_DEMO_NUM_VAL), --minutes (FLOWS_DEMO_MINUTES),
--max-epochs (FLOWS_DEMO_MAX_EPOCHS), --max-steps (FLOWS_DEMO_MAX_STEPS), --threads (FLOWS_DEMO_THREADS;
0 = auto); extra dotlist overrides for the fit go after `--` (or in FLOWS_DEMO_OVERRIDES, space-separated).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from flows.allocator import keep_freed_memory
from flows.io.atomic import atomic_write_text

SUMMARY_KEYS = ("minADE", "minFDE", "MissRate", "OverlapRate", "mAP", "soft_mAP")
DEMO_CONFIG = Path(__file__).resolve().parents[2] / "configs" / "demo.yaml"
# the cosine schedule of a demo stopped by --minutes (measured: ~1.5-3.5 steps/s for 10 minutes on 2 busy cores)
DEMO_SCHEDULE_STEPS = 1500


def _env(name: str, default: Any, cast=int) -> Any:
    value = os.environ.get(name)
    return cast(value) if value not in (None, "") else default


def constant_velocity(batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """One trajectory per valid target, x + v t at 10 Hz in the scene frame: [R, 1, 80, 2], score [R, 1]."""
    current = batch["gt"]["target_current"]  # [B, N, 7] x, y, heading, vx, vy, length, width
    mask = batch["target_mask"].bool()
    cur = current[mask].double()  # [R, 7]
    t = torch.arange(1, 81, dtype=torch.float64, device=cur.device) / 10.0  # [80]
    traj = cur[:, None, :2] + cur[:, None, 3:5] * t[None, :, None]  # [R, 80, 2]
    return traj[:, None], torch.ones(traj.shape[0], 1, dtype=torch.float64, device=cur.device)


def constant_velocity_predictions(scenario_paths) -> dict[str, np.ndarray]:
    """`constant_velocity` for the tracks_to_predict of Scenario TFRecords: contracts §6 arrays (global frame, K = 1)."""
    from flows.metrics.evaluate import iter_scenario_protos
    from flows.metrics.ground_truth import from_scenarios

    scenarios = list(iter_scenario_protos(scenario_paths))
    gt = from_scenarios(scenarios, official_float32=False)
    current = torch.zeros(1, gt.states.shape[0], 7, dtype=torch.float64)
    current[0, :, :5] = gt.states[:, 0]
    traj, score = constant_velocity({"gt": {"target_current": current},
                                     "target_mask": torch.ones(1, current.shape[1], dtype=torch.bool)})
    return {"scenario_id": np.array([gt.scenario_ids[i] for i in gt.scene_index.tolist()], dtype=str),
            "object_id": gt.object_id.numpy().astype(np.int64), "trajectory": traj.numpy(), "score": score.numpy()}


@torch.no_grad()
def baseline_report(loader) -> dict:
    """Official metrics of the constant-velocity baseline over `loader` (same code as the model's)."""
    from flows.metrics.ground_truth import from_batch
    from flows.metrics.motion_metrics import MotionMetrics

    metric = MotionMetrics()
    for batch in loader:
        traj, score = constant_velocity(batch)
        if traj.shape[0]:
            metric.update(traj, score, from_batch(batch))
    return metric.compute()


def field_diagnostics(ckpt: Path, val: Path) -> dict[str, float]:
    """The displacement field's cosine and norm ratio to its target at (t = 0, d = 1) and the one-step roughness ratio."""
    from flows.analysis import scale, smoothness
    from flows.analysis.common import open_inputs

    inputs = open_inputs(ckpt, val, batch_size=32)
    rough = smoothness.analyze(inputs).data["rows"][0]
    out = {"roughness_ratio": rough["ratio"], "roughness": rough["prediction"], "roughness_gt": rough["ground_truth"]}
    if inputs.model.field_enabled:
        row = scale.analyze(inputs, points=((0.0, 1.0),)).data["rows"][0]  # tau = 0: deterministic anchors
        out.update(cosine_t0_d1=row["cosine"], norm_ratio_t0_d1=row["displacement_rms"] / row["target_rms"])
    return out


def _averages(report: dict) -> dict[str, float]:
    return {k: float(report["average"][k]) for k in SUMMARY_KEYS}


def auto_threads(max_threads: int = 2) -> int:
    """Intra-op threads for this run: up to max_threads, fewer when other processes already keep the cores busy.

    On an oversubscribed CPU every extra intra-op thread waits at each op's barrier for a core;
    measured on the shared 2-core machine (load 8) a training step took 5x longer with 2 threads than with 1.
    """
    cpus = os.cpu_count() or 1
    try:
        busy = os.getloadavg()[0]
    except OSError:  # not available on this platform
        busy = 0.0
    return max(1, min(max_threads, cpus, int(cpus - busy + 0.5)))


def _run(cmd: list[str]) -> None:
    from flows.cli import main

    print("$ flows " + " ".join(shlex.quote(c) for c in cmd), flush=True)
    rc = main(cmd)
    if rc != 0:
        raise SystemExit(f"demo: `flows {' '.join(cmd)}` failed with exit code {rc}")


def prepare_data(out: Path, num_train: int, num_val: int, seed: int) -> Path:
    """Synthesise and prep train/val (skipped when a split's manifest is already there)."""
    data = out / "data"
    for split, n, s in (("train", num_train, seed), ("val", num_val, seed + 100_003)):
        if (data / split / "manifest.json").is_file():
            print(f"{data / split}: already prepared", flush=True)
            continue
        raw = out / "synth" / split
        shards = max(1, min(8, n // 250))
        _run(["synth", "--out", str(raw), "--num-scenes", str(n), "--seed", str(s), "--shards", str(shards)])
        _run(["prep", "--input", str(raw / "*"), "--output", str(data / split), "--split", split,
              "--workers", str(min(2, shards)), "--no-progress"])
    return data


def write_json_atomic(obj: dict, path: Path) -> None:
    """JSON, written to a temp name then renamed."""
    atomic_write_text(path, json.dumps(obj, indent=2))


def main(argv: list[str] | None = None) -> int:
    """Run the demo end to end."""
    argv = list(sys.argv[1:] if argv is None else argv)
    extra: list[str] = []
    if "--" in argv:
        i = argv.index("--")
        argv, extra = argv[:i], argv[i + 1 :]
    p = argparse.ArgumentParser(prog="python -m flows.demo", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="runs/demo")
    p.add_argument("--num-train", type=int, default=_env("FLOWS_DEMO_NUM_TRAIN", 1800))
    p.add_argument("--num-val", type=int, default=_env("FLOWS_DEMO_NUM_VAL", 200))
    p.add_argument("--minutes", type=float, default=_env("FLOWS_DEMO_MINUTES", 10.0, float))
    p.add_argument("--max-epochs", type=int, default=_env("FLOWS_DEMO_MAX_EPOCHS", 12))
    p.add_argument("--max-steps", type=int, default=_env("FLOWS_DEMO_MAX_STEPS", -1))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=_env("FLOWS_DEMO_THREADS", 0),
                   help="torch intra-op threads (0: 2, or 1 when the machine is already busy)")
    p.add_argument("--config", default=str(DEMO_CONFIG))
    args = p.parse_args(argv)
    extra = extra + shlex.split(os.environ.get("FLOWS_DEMO_OVERRIDES", ""))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    keep_freed_memory()  # freed tensor memory stays mapped for reuse (flows.allocator)
    threads = args.threads if args.threads > 0 else auto_threads()
    torch.set_num_threads(threads)
    print(f"demo: {threads} torch thread(s)", flush=True)
    start = time.time()

    data = prepare_data(out, args.num_train, args.num_val, args.seed)
    run_dir = out / "run"
    seconds = int(args.minutes * 60)
    max_time = f"00:{seconds // 3600:02d}:{(seconds % 3600) // 60:02d}:{seconds % 60:02d}"
    # a run stopped by the clock has no step count for the cosine schedule to follow: its length is given
    schedule = [f"optim.total_steps={DEMO_SCHEDULE_STEPS}"] if args.max_steps <= 0 else []
    # the demo owns out/run: each demo trains afresh
    _run(["fit", "--overwrite", "--config", args.config, f"data.root={data}", f"run.dir={run_dir}", f"seed={args.seed}",
          f"trainer.max_epochs={args.max_epochs}", f"trainer.max_steps={args.max_steps}",
          f"trainer.max_time={max_time}", *schedule, *extra])

    from flows.evaluation import eval_loader, evaluate_loader, load_predictor
    from flows.metrics.report import format_table

    export = run_dir / "export" / "flows.ckpt"
    predictor = load_predictor(export)
    loader = eval_loader(predictor, data / "val", num_workers=0)
    model_report = evaluate_loader(predictor, loader)
    base_report = baseline_report(loader)
    summary = {"model": _averages(model_report), "baseline_constant_velocity": _averages(base_report),
               "field": field_diagnostics(export, data / "val")}
    write_json_atomic({**summary, "num_train": args.num_train, "num_val": args.num_val,
                       "seconds": round(time.time() - start, 1)}, out / "summary.json")
    reports = {"model": model_report, "baseline_constant_velocity": base_report}
    write_json_atomic(reports, out / "metrics.json")

    print("\nFlowS (demo config) on the synthetic validation scenes:\n" + format_table(model_report))
    print("\nconstant-velocity baseline, same scenes:\n" + format_table(base_report))
    fd = summary["field"]
    if "cosine_t0_d1" in fd:
        print(f"\nthe field at (t = 0, d = 1): cosine to its target {fd['cosine_t0_d1']:.3f}, norm ratio "
              f"{fd['norm_ratio_t0_d1']:.3f}")
    print(f"one-step roughness (mean |second difference|): {fd['roughness_ratio']:.2f}x the ground truth's")
    print(f"\n{'':<12}" + "".join(f"{k:>12}" for k in SUMMARY_KEYS))
    for name, row in (("FlowS", summary["model"]), ("const. vel.", summary["baseline_constant_velocity"])):
        print(f"{name:<12}" + "".join(f"{row[k]:>12.4f}" for k in SUMMARY_KEYS))
    plots = sorted((run_dir / "plots").glob("*.png"))
    print("\nplots:\n  " + "\n  ".join(str(p) for p in plots) if plots else "\nplots: none")
    print(f"exported checkpoint: {export}\nsummary: {out / 'summary.json'}")
    better = summary["model"]["minADE"] < summary["baseline_constant_velocity"]["minADE"] and \
        summary["model"]["mAP"] > summary["baseline_constant_velocity"]["mAP"]
    print("model beats the constant-velocity baseline on minADE and mAP" if better
          else "note: the model does not beat the baseline on both minADE and mAP (train longer?)")
    return 0 if np.isfinite(summary["model"]["minADE"]) else 1


if __name__ == "__main__":
    sys.exit(main())
