"""Latency of an ensemble of M = 2, 4, 6 members relative to one member (CPU), batched (stacked weights over a
member-folded batch, `stacking: always`) versus sequential (`stacking: never`) and the default (`stacking: auto`),
and the pooling share.

Members share the demo architecture (random weights: latency only; normalisation statistics of synthetic
training scenes, so candidates come out in metres with a realistic spread). "One member" is FlowsModel.predict
(encoder, prior, field, scoring and its own NMS); an ensemble call is EnsembleModel.predict (every member's
candidates, one pooled aggregation). Each setting (threads x scenes per batch) is measured in interleaved
rounds; ratios are medians of the per-round ratios to the single member of the same round, so the load
changes of this shared machine hit both sides of a ratio alike.

Target: M members of one architecture cost less than M times one member. Writes bench/results/ensemble.json.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path

import torch

from data_prep.normalization import NormalizationAccumulator
from data_prep.scenario_features import extract_scene
from data_prep.synth.generate import generate_scenarios
from flows.config import load_config, to_dict
from flows.config.provenance import bench_code_state
from flows.data.collate import collate_scenes
from flows.data.features import scene_to_sample
from flows.ensemble.aggregate import aggregate
from flows.ensemble.ensemble_model import EnsembleModel
from flows.io.atomic import atomic_write_text
from flows.model.flows_model import FlowsModel

REPO = Path(__file__).resolve().parents[1]


def train_normalization(num_scenes: int = 64, seed: int = 1) -> dict:
    """The manifest `normalization` entry of a few synthetic training scenes: members then predict in metres
    with realistic spread (identity statistics would put every random member's candidates within centimetres
    of each other, an unrealistic load on duplicate merging)."""
    acc = NormalizationAccumulator()
    for scenario in generate_scenarios(num_scenes, seed=seed):
        acc.add_scene(extract_scene(scenario, "train"))
    return acc.result()


def make_batch(batch_size: int, max_agents: int, max_map: int, seed: int = 0) -> dict:
    """A collated batch of synthetic validation scenes."""
    scenes = [extract_scene(s, "val") for s in generate_scenarios(batch_size, seed=seed)]
    return collate_scenes([scene_to_sample(s, max_agents, max_map) for s in scenes])


def interleaved(fns: dict, repeats: int, warmup: int = 2) -> dict[str, dict[str, list[float]]]:
    """Wall and CPU (process) ms of every fn in every round; fns run round by round."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    out: dict[str, dict[str, list[float]]] = {k: {"wall": [], "cpu": []} for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            c0, t0 = time.process_time(), time.perf_counter()
            fn()
            out[k]["wall"].append((time.perf_counter() - t0) * 1000)
            out[k]["cpu"].append((time.process_time() - c0) * 1000)
    return out


def paired_ratio(num: list[float], den: list[float]) -> float:
    """Median over rounds of num / den of the same round."""
    return statistics.median(a / b for a, b in zip(num, den, strict=True))


def measure(models: list[FlowsModel], batch: dict, sizes: list[int], repeats: int, threads: int) -> list[dict]:
    """One row per M for the current thread count and batch."""
    rows = []
    for M in sizes:
        stacked = EnsembleModel(models[:M], groups=[list(range(M))], stacking="always").eval()
        sequential = EnsembleModel(models[:M], groups=[list(range(M))], stacking="never").eval()
        auto = EnsembleModel(models[:M], groups=[list(range(M))], stacking="auto").eval()
        members = sequential.member_outputs(batch)
        t = interleaved({
            "single": lambda: models[0].predict(batch),
            "batched": lambda e=stacked: e.predict(batch),
            "sequential": lambda e=sequential: e.predict(batch),
            "auto": lambda e=auto: e.predict(batch),
            "aggregate": lambda e=stacked, m=members: aggregate(m, e.weights, e.aggregation, e.nms_args, e.merge_tol, e.ranking, batch["target_mask"]),
        }, repeats)
        med = {k: {c: statistics.median(v[c]) for c in ("wall", "cpu")} for k, v in t.items()}
        ratio = {k: {c: paired_ratio(t[k][c], t["single"][c]) for c in ("wall", "cpu")} for k in ("batched", "sequential", "auto")}
        rows.append({
            "threads": threads,
            "batch_scenes": int(batch["agent_mask"].shape[0]),
            "targets": int(batch["target_mask"].sum()),
            "members": M,
            "single_cpu_ms": round(med["single"]["cpu"], 2), "batched_cpu_ms": round(med["batched"]["cpu"], 2),
            "sequential_cpu_ms": round(med["sequential"]["cpu"], 2), "aggregate_cpu_ms": round(med["aggregate"]["cpu"], 2),
            # Latency ratios (wall clock): what the target is about.
            "batched_vs_single_wall": round(ratio["batched"]["wall"], 3),
            "sequential_vs_single_wall": round(ratio["sequential"]["wall"], 3),
            "auto_vs_single_wall": round(ratio["auto"]["wall"], 3),  # the default (`stacking: auto`)
            "auto_members_per_pass": auto._auto_chunk(torch.device("cpu"), int(batch["agent_mask"].shape[0]), M),
            # Work ratios (CPU time of all threads).
            "batched_vs_single": round(ratio["batched"]["cpu"], 3),
            "sequential_vs_single": round(ratio["sequential"]["cpu"], 3),
            "auto_vs_single": round(ratio["auto"]["cpu"], 3),
            "aggregate_fraction_of_sequential": round(med["aggregate"]["cpu"] / med["sequential"]["cpu"], 4),
            "batched_below_M_times_single": ratio["batched"]["wall"] < M,
            "sequential_below_M_times_single": ratio["sequential"]["wall"] < M,
            "auto_below_M_times_single": ratio["auto"]["wall"] < M,
            "wall_ms": {k: round(v["wall"], 2) for k, v in med.items()},
        })
        print(json.dumps(rows[-1]), flush=True)
    return rows


def main() -> None:
    """Run the sweep, print and write the JSON."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--config", default=str(REPO / "configs" / "demo.yaml"))
    ap.add_argument("--members", default="2,4,6")
    ap.add_argument("--batch-sizes", default="1,4", help="scenes per batch, comma-separated")
    ap.add_argument("--threads", default="1,2", help="torch intra-op thread counts, comma-separated")
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--out", default=str(REPO / "bench" / "results" / "ensemble.json"))
    args = ap.parse_args()
    cfg = to_dict(load_config(args.config))
    data = cfg.get("data") or {}
    sizes = [int(m) for m in args.members.split(",")]
    normalization = train_normalization()
    models = []
    for seed in range(max(sizes)):
        torch.manual_seed(seed)
        models.append(FlowsModel.build(cfg["model"], normalization).eval())
    rows = []
    with torch.no_grad():
        for threads in (int(x) for x in args.threads.split(",")):
            torch.set_num_threads(threads)
            for bs in (int(x) for x in args.batch_sizes.split(",")):
                batch = make_batch(bs, int(data.get("max_agents", 48)), int(data.get("max_map", 160)))
                rows += measure(models, batch, sizes, args.repeats, threads)
    met = {f"threads{r['threads']}_batch{r['batch_scenes']}_M{r['members']}": {
        "batched": r["batched_below_M_times_single"], "sequential": r["sequential_below_M_times_single"],
        "auto": r["auto_below_M_times_single"]} for r in rows}
    result = {
        "commit": bench_code_state(),
        "device": "cpu", "cpu_count": len(os.sched_getaffinity(0)),
        "config": str(Path(args.config).name), "repeats": args.repeats,
        # glibc allocator settings in force (see docs/decisions.md "Ensemble execution").
        "malloc_env": {k: v for k, v in os.environ.items() if k.startswith("MALLOC_")},
        "results": rows,
        "target_met_wall": met,
        "default_stacking_on_cpu": "stacking: auto = stacked passes of at most 8 // batch_scenes members "
                                   "(auto_members_per_pass; 1 = member by member)",
        "note": "shared 2-core VM whose speed drifts by up to 1.5x within minutes: each ratio is the median of "
                "per-round ratios to the single member measured in the same round (medians of absolute times beside)",
    }
    atomic_write_text(args.out, json.dumps(result, indent=2))
    print(json.dumps({k: result[k] for k in ("target_met_wall", "default_stacking_on_cpu")}, indent=2))


if __name__ == "__main__":
    main()
