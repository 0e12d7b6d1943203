"""Latency of an ensemble of M = 2, 4, 6 members relative to one member (CPU), batched (stacked weights,
torch.func vmap) versus sequential (the CPU default, `stacking: auto`), and the pooling + NMS share. Members
share the demo architecture (random weights: latency only).

Target: M members of one architecture cost less than M times one member. Writes bench/results/ensemble.json.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import torch

from data_prep.scenario_features import extract_scene
from data_prep.synth.generate import generate_scenarios
from flows.config import load_config, to_dict
from flows.data.collate import collate_scenes
from flows.data.features import scene_to_sample
from flows.ensemble.aggregate import aggregate
from flows.ensemble.ensemble_model import EnsembleModel
from flows.model.flows_model import FlowsModel

REPO = Path(__file__).resolve().parents[1]


def make_batch(batch_size: int, max_agents: int, max_map: int, seed: int = 0) -> dict:
    """A collated batch of synthetic validation scenes."""
    scenes = [extract_scene(s, "val") for s in generate_scenarios(batch_size, seed=seed)]
    return collate_scenes([scene_to_sample(s, max_agents, max_map) for s in scenes])


def interleaved_ms(fns: dict, repeats: int, warmup: int = 2) -> dict[str, dict[str, float]]:
    """Median wall and CPU (process) time of each fn in ms, run round by round so load changes hit all alike."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    wall: dict[str, list[float]] = {k: [] for k in fns}
    cpu: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            c0, t0 = time.process_time(), time.perf_counter()
            fn()
            wall[k].append((time.perf_counter() - t0) * 1000)
            cpu[k].append((time.process_time() - c0) * 1000)
    return {k: {"wall": statistics.median(wall[k]), "cpu": statistics.median(cpu[k])} for k in fns}


def main() -> None:
    """Run the sweep, print and write the JSON."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--config", default=str(REPO / "configs" / "demo.yaml"))
    ap.add_argument("--members", default="2,4,6")
    ap.add_argument("--batch-size", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=str(REPO / "bench" / "results" / "ensemble.json"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg = to_dict(load_config(args.config))
    data = cfg.get("data") or {}
    batch = make_batch(args.batch_size, int(data.get("max_agents", 48)), int(data.get("max_map", 160)))
    sizes = [int(m) for m in args.members.split(",")]
    models = []
    for seed in range(max(sizes)):
        torch.manual_seed(seed)
        models.append(FlowsModel.build(cfg["model"]).eval())
    with torch.no_grad():
        rows = []
        for M in sizes:
            batched = EnsembleModel(models[:M], groups=[list(range(M))], stacking="always").eval()
            sequential = EnsembleModel(models[:M]).eval()
            members = batched.member_outputs(batch)
            t = interleaved_ms({
                "single": lambda: models[0].predict(batch),
                "batched": lambda e=batched: e.predict(batch),
                "sequential": lambda e=sequential: e.predict(batch),
                "aggregate": lambda e=batched, m=members: aggregate(m, e.weights, e.aggregation, e.nms_args, e.merge_tol),
            }, args.repeats)
            single = t["single"]["cpu"]
            rows.append({
                "members": M,
                "single_cpu_ms": round(single, 2), "batched_cpu_ms": round(t["batched"]["cpu"], 2),
                "sequential_cpu_ms": round(t["sequential"]["cpu"], 2), "aggregate_cpu_ms": round(t["aggregate"]["cpu"], 2),
                "batched_vs_single": round(t["batched"]["cpu"] / single, 3),
                "sequential_vs_single": round(t["sequential"]["cpu"] / single, 3),
                "aggregate_fraction_of_sequential": round(t["aggregate"]["cpu"] / t["sequential"]["cpu"], 4),
                "batched_below_M_times_single": t["batched"]["cpu"] < M * single,
                "sequential_below_M_times_single": t["sequential"]["cpu"] < M * single,
                "wall_ms": {k: round(v["wall"], 2) for k, v in t.items()},
            })
    result = {
        "device": "cpu", "threads": args.threads, "config": str(Path(args.config).name),
        "batch_scenes": args.batch_size, "targets": int(batch["target_mask"].sum()),
        "results": rows, "default_stacking_on_cpu": "sequential (stacking: auto)",
        "note": "shared 2-core machine loaded by other jobs: ratios use CPU (process) time medians of "
                "interleaved rounds, which load disturbs far less than wall time (wall medians beside them)",
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    tmp.write_text(json.dumps(result, indent=2))
    tmp.replace(out)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
