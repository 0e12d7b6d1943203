"""Loader benchmark: ms per scene per worker (shard read + scene_to_sample + collate at batch 32).

Single process (num_workers=0), on the real WOMD sample's prepared scene (repeated) and on synthetic
scenes (`data_prep.synth`, skipped when absent). Writes bench/results/loader.json and prints it.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from data_prep.scenario_features import extract_scene
from data_prep.scenarios import iter_scenarios
from data_prep.shards import SCHEMA_VERSION, ShardWriter, write_manifest
from flows.data.collate import collate_scenes
from flows.data.dataset import SceneDataset
from flows.io.atomic import atomic_write_text

REPO = Path(__file__).resolve().parents[1]
SAMPLE = Path(os.environ.get("FLOWS_SHARED_DIR", REPO.parent / "shared")) / "womd_sample" / "motion_data_one_scenario.tfrecord"
RESULTS = REPO / "bench" / "results" / "loader.json"
TARGET_MS = 2.5
MTR_REFERENCE = {
    "getitem_ms_per_scene": [24.0, 29.0],
    "collate_ms_per_target_agent": 8.0,
    "tensor_mb_per_target_agent": 0.8,
    "tensor_mb_per_scene": [2.0, 3.0],
    "note": "reference figures for MTR's dataset on the same real scenarios and machine kind (issue 2); not measured here",
}


def _write_split(directory: Path, scenes: list[dict]) -> Path:
    """One shard + manifest (the loader only needs the shard layout and sha256)."""
    directory.mkdir(parents=True, exist_ok=True)
    writer = ShardWriter(directory / "bench-00000.shard")
    for scene in scenes:
        writer.add(scene)
    digest, size = writer.close()
    write_manifest(
        directory,
        {
            "schema_version": SCHEMA_VERSION,
            "split": "val",
            "num_scenes": len(scenes),
            "num_targets": int(sum(len(s["target_index"]) for s in scenes)),
            "num_skipped_records": 0,
            "skipped": [],
            "shards": [{"name": "bench-00000.shard", "num_scenes": len(scenes), "sha256": digest, "bytes": size}],
            "created_by": "bench/loader.py",
        },
    )
    return directory


def _tensor_bytes(obj) -> int:
    if isinstance(obj, torch.Tensor):
        return obj.numel() * obj.element_size()
    if isinstance(obj, dict):
        return sum(_tensor_bytes(v) for v in obj.values())
    return 0


def measure(split_dir: Path, max_agents: int, max_map: int, batch_size: int, repeats: int) -> dict:
    """Time full passes over the split: per-scene getitem, collate, and the DataLoader total."""
    ds = SceneDataset(split_dir, max_agents, max_map, verify=True)
    n = len(ds)
    # warm-up: page the map in, first-call overheads
    collate_scenes([ds[i] for i in range(min(n, batch_size))])
    getitem_ms, collate_ms, total_ms = [], [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        samples = [ds[i] for i in range(n)]
        t1 = time.perf_counter()
        for k in range(0, n, batch_size):
            collate_scenes(samples[k : k + batch_size])
        t2 = time.perf_counter()
        getitem_ms.append((t1 - t0) * 1e3 / n)
        collate_ms.append((t2 - t1) * 1e3 / n)
        loader = DataLoader(ds, batch_size=batch_size, num_workers=0, collate_fn=collate_scenes)
        t3 = time.perf_counter()
        batches = 0
        for _batch in loader:
            batches += 1
        total_ms.append((time.perf_counter() - t3) * 1e3 / n)
    batch = collate_scenes([ds[i] for i in range(min(n, batch_size))])
    sample = ds[0]
    sample_bytes = sum(v.nbytes for v in sample.values() if isinstance(v, np.ndarray)) + sum(
        v.nbytes for v in sample["gt"].values()
    )
    targets = float(np.mean([len(ds.scene(i)["target_index"]) for i in range(n)]))
    shard_bytes = sum(e["bytes"] for e in ds.manifest["shards"])
    return {
        "num_scenes": n,
        "batch_size": batch_size,
        "max_agents": max_agents,
        "max_map": max_map,
        "repeats": repeats,
        "ms_per_scene": round(statistics.median(total_ms), 4),
        "ms_per_scene_min": round(min(total_ms), 4),
        "getitem_ms_per_scene": round(statistics.median(getitem_ms), 4),
        "collate_ms_per_scene": round(statistics.median(collate_ms), 4),
        "targets_per_scene": targets,
        "tensor_bytes_per_scene_unpadded": int(sample_bytes),
        "tensor_bytes_per_scene_padded": int(_tensor_bytes(batch) / batch["agent_pose"].shape[0]),
        "shard_bytes_per_scene": int(shard_bytes / n),
        "agents_per_scene": int(sample["agent_pose"].shape[0]),
        "map_segments_per_scene": int(sample["map_pose"].shape[0]),
        "meets_target": statistics.median(total_ms) <= TARGET_MS,
    }


def real_scenes(copies: int) -> list[dict]:
    """The real sample's scene record, repeated under distinct scenario ids."""
    (_, scenario), = list(iter_scenarios(SAMPLE))
    scene = extract_scene(scenario, "val")
    return [{**scene, "scenario_id": f"{scene['scenario_id']}-{k}"} for k in range(copies)]


def synthetic_scenes(count: int, seed: int) -> list[dict]:
    """Synthetic WOMD-format scenarios through the same extract_scene."""
    from data_prep.synth.generate import generate_scenarios

    return [extract_scene(s, "train") for s in generate_scenarios(count, seed)]


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark, write bench/results/loader.json, print it."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--copies", type=int, default=128, help="repeats of the real scene")
    parser.add_argument("--synthetic", type=int, default=64, help="synthetic scenes (0: skip)")
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--max-agents", type=int, default=128)
    parser.add_argument("--max-map", type=int, default=768)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    result: dict = {
        "benchmark": "loader",
        "what": "ms per scene per worker: shard read + scene_to_sample + collate_scenes (num_workers=0)",
        "target_ms_per_scene": TARGET_MS,
        "mtr_reference": MTR_REFERENCE,
        "machine": f"{os.cpu_count()} CPUs visible; shared by several engineers while measured (timings noisy)",
        "python": sys.version.split()[0],
        "torch_threads": torch.get_num_threads(),
    }
    with tempfile.TemporaryDirectory(prefix="flows-bench-loader-") as tmp:
        split = _write_split(Path(tmp) / "real", real_scenes(args.copies))
        result["real"] = measure(split, args.max_agents, args.max_map, args.batch_size, args.repeats)
        result["real"]["speedup_vs_mtr_getitem"] = round(24.0 / result["real"]["ms_per_scene"], 1)
        if args.synthetic > 0:
            try:
                scenes = synthetic_scenes(args.synthetic, seed=0)
            except ImportError as exc:
                result["synthetic"] = {"skipped": f"data_prep.synth not available: {exc}"}
            else:
                split = _write_split(Path(tmp) / "synthetic", scenes)
                result["synthetic"] = measure(split, args.max_agents, args.max_map, args.batch_size, args.repeats)
        else:
            result["synthetic"] = {"skipped": "--synthetic 0"}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out, json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
