"""Latency of an ensemble of M = 2, 4, 6 members relative to one member (CPU), batched (stacked weights,
torch.func vmap) versus sequential. Members share the demo architecture (random weights: latency only).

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
from flows.ensemble.ensemble_model import EnsembleModel
from flows.model.flows_model import FlowsModel

REPO = Path(__file__).resolve().parents[1]


def make_batch(batch_size: int, max_agents: int, max_map: int, seed: int = 0) -> dict:
    """A collated batch of synthetic validation scenes."""
    scenes = [extract_scene(s, "val") for s in generate_scenarios(batch_size, seed=seed)]
    return collate_scenes([scene_to_sample(s, max_agents, max_map) for s in scenes])


def median_ms(fn, repeats: int, warmup: int = 2) -> float:
    """Median wall time of fn() in milliseconds, warm-up calls excluded."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1000)
    return statistics.median(times)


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
        single = median_ms(lambda: models[0].predict(batch), args.repeats)
        rows = []
        for M in sizes:
            batched = EnsembleModel(models[:M], groups=[list(range(M))]).eval()
            sequential = EnsembleModel(models[:M]).eval()
            t_b = median_ms(lambda e=batched: e.predict(batch), args.repeats)
            t_s = median_ms(lambda e=sequential: e.predict(batch), args.repeats)
            rows.append({
                "members": M, "batched_ms": round(t_b, 2), "sequential_ms": round(t_s, 2),
                "batched_vs_single": round(t_b / single, 3), "sequential_vs_single": round(t_s / single, 3),
                "batched_below_M_times_single": t_b < M * single,
            })
    result = {
        "device": "cpu", "threads": args.threads, "config": str(Path(args.config).name),
        "batch_scenes": args.batch_size, "targets": int(batch["target_mask"].sum()),
        "single_member_ms": round(single, 2), "results": rows,
        "note": "shared 2-core machine loaded by other jobs: timings are noisy",
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    tmp.write_text(json.dumps(result, indent=2))
    tmp.replace(out)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
