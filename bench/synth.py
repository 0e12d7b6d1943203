"""Synthetic-scene benchmark: time for `flows synth` to write N scenes (default 2,000), and the
dataset's statistics (agents and map features per scene, target type mix, turn classes of the
vehicle targets, share of vehicle targets whose history leaves the turn open).
Writes bench/results/synth.json and prints it. Single process.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from data_prep.proto import scenario_pb2
from data_prep.synth.generate import CURRENT_INDEX, generate_batch, write_synth
from data_prep.tfrecord import iter_records
from flows.io.atomic import atomic_write_text

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "bench" / "results" / "synth.json"
TYPES = {1: "VEHICLE", 2: "PEDESTRIAN", 3: "CYCLIST"}


def _turn_class(heading: np.ndarray, valid: np.ndarray) -> str:
    last = np.nonzero(valid)[0][-1]
    dh = (heading[last] - heading[CURRENT_INDEX] + np.pi) % (2 * np.pi) - np.pi
    return "left" if dh > np.pi / 6 else "right" if dh < -np.pi / 6 else "straight"


def dataset_statistics(paths: list[Path]) -> dict:
    """Per-scene counts and target mixes of the written files."""
    agents, valid_now, features, points, targets = [], [], [], [], []
    kinds = collections.Counter()
    agent_types = collections.Counter()
    target_types = collections.Counter()
    turns = collections.Counter()
    signalised = 0
    for path in paths:
        for rec in iter_records(path):
            sc = scenario_pb2.Scenario.FromString(rec.data)
            agents.append(len(sc.tracks))
            valid_now.append(sum(t.states[CURRENT_INDEX].valid for t in sc.tracks))
            features.append(len(sc.map_features))
            n_pts = 0
            for f in sc.map_features:
                k = f.WhichOneof("feature_data")
                kinds[k] += 1
                sub = getattr(f, k)
                n_pts += len(sub.polyline) if hasattr(sub, "polyline") else len(getattr(sub, "polygon", []))
            points.append(n_pts)
            signalised += any(len(d.lane_states) for d in sc.dynamic_map_states)
            for t in sc.tracks:
                agent_types[TYPES[t.object_type]] += 1
            targets.append(len(sc.tracks_to_predict))
            for r in sc.tracks_to_predict:
                t = sc.tracks[r.track_index]
                target_types[TYPES[t.object_type]] += 1
                if t.object_type == 1:
                    h = np.array([s.heading for s in t.states])
                    v = np.array([s.valid for s in t.states])
                    turns[_turn_class(h, v)] += 1
    n = len(agents)

    def summary(x):
        return {"mean": round(float(np.mean(x)), 2), "min": int(np.min(x)), "max": int(np.max(x))}

    return {
        "scenes": n,
        "agents_per_scene": summary(agents),
        "agents_valid_at_current_per_scene": summary(valid_now),
        "agent_type_share": {k: round(v / sum(agent_types.values()), 3) for k, v in agent_types.items()},
        "map_features_per_scene": summary(features),
        "map_feature_kinds_per_scene": {k: round(v / n, 2) for k, v in sorted(kinds.items())},
        "map_points_per_scene": summary(points),
        "signalised_scene_share": round(signalised / n, 3),
        "targets_per_scene": summary(targets),
        "target_type_share": {k: round(v / sum(target_types.values()), 3) for k, v in target_types.items()},
        "vehicle_target_turn_classes": {k: round(v / sum(turns.values()), 3) for k, v in turns.items()},
    }


def ambiguity(num_scenes: int, seed: int) -> dict:
    """Share of approaching vehicles (3-30 m before the stop line at > 2 m/s, valid history) whose history group
    (layout, lane index, lane count, 10 m distance bin, 5 m/s speed bin) holds >= 2 turn classes of >= 15%."""
    groups = collections.defaultdict(list)
    for start in range(0, num_scenes, 32):
        for payload, info in generate_batch(seed, list(range(start, min(start + 32, num_scenes)))):
            sc = scenario_pb2.Scenario.FromString(payload)
            for t, ti in zip(sc.tracks, info.tracks, strict=True):
                v = np.array([s.valid for s in t.states])
                if ti.kind != "vehicle" or not 3.0 < ti.to_stop_line < 30.0 or not v[:CURRENT_INDEX + 1].all():
                    continue
                if v[CURRENT_INDEX + 1:].sum() < 40:
                    continue
                st = t.states[CURRENT_INDEX]
                speed = float(np.hypot(st.velocity_x, st.velocity_y))
                if speed < 2.0:  # queued or stopped: no decision pending in the next seconds
                    continue
                key = (info.layout, ti.lane_index, ti.num_lanes, int(ti.to_stop_line // 10), int(speed // 5))
                groups[key].append(_turn_class(np.array([s.heading for s in t.states]), v))
    total = sum(len(g) for g in groups.values())
    amb = sum(len(g) for g in groups.values()
              if len(g) >= 3 and sum(c / len(g) >= 0.15 for c in collections.Counter(g).values()) >= 2)
    classes = collections.Counter(c for g in groups.values() for c in g)
    return {"approaching_vehicles": total, "share_with_open_turn": round(amb / max(total, 1), 3),
            "turn_classes": {k: round(v / max(total, 1), 3) for k, v in classes.items()}}


def main() -> None:
    """Run the benchmark and write bench/results/synth.json."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--num-scenes", type=int, default=2000)
    ap.add_argument("--shards", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--ambiguity-scenes", type=int, default=200)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        cpu0 = time.process_time()
        paths = write_synth(tmp, args.num_scenes, args.seed, args.shards)
        wall = time.perf_counter() - t0
        cpu = time.process_time() - cpu0
        size = sum(p.stat().st_size for p in paths)
        stats = dataset_statistics(paths)
    result = {
        "benchmark": "synth",
        "machine": f"{platform.machine()} {os.cpu_count()} cpu(s), shared with other jobs (timings noisy)",
        "num_scenes": args.num_scenes,
        "shards": args.shards,
        "seed": args.seed,
        "wall_s": round(wall, 2),
        "cpu_s": round(cpu, 2),
        "ms_per_scene_wall": round(1000 * wall / args.num_scenes, 2),
        "scenes_per_s": round(args.num_scenes / wall, 1),
        "bytes_per_scene": int(size / args.num_scenes),
        "statistics": stats,
        "multimodality": ambiguity(args.ambiguity_scenes, args.seed + 1),
    }
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(RESULTS, json.dumps(result, indent=1) + "\n")
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
