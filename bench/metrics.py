"""Throughput of MotionMetrics at validation scale (synthetic): seconds on one core, peak memory.

Synthetic scenes: `--targets-per-scene` targets among `--objects` objects per scene, GT on smooth
random paths, 6 noisy modes at 10 Hz. Only the metric (update + compute) is timed. Writes
bench/results/metrics.json.
"""

from __future__ import annotations

import argparse
import json
import resource
import time
from pathlib import Path

import torch

from flows.io.atomic import atomic_write_text
from flows.metrics.ground_truth import TargetGroundTruth
from flows.metrics.motion_metrics import MotionMetrics

POINTS = [5 * (i + 1) for i in range(16)]


def synthetic_chunk(num_scenes: int, targets: int, objects: int, g: torch.Generator):
    """GT + predictions for `num_scenes` scenes (all objects move on random arcs)."""
    S, A, N = num_scenes, objects, targets
    t = torch.arange(81, dtype=torch.float64) / 10.0
    speed = torch.rand(S, A, 1, generator=g, dtype=torch.float64) * 15
    heading0 = (torch.rand(S, A, 1, generator=g, dtype=torch.float64) * 2 - 1) * torch.pi
    turn = torch.randn(S, A, 1, generator=g, dtype=torch.float64) * 0.05
    heading = heading0 + turn * t
    start = torch.rand(S, A, 2, generator=g, dtype=torch.float64) * 150
    x = start[..., :1] + torch.cumsum(speed * torch.cos(heading) * 0.1, -1)
    y = start[..., 1:] + torch.cumsum(speed * torch.sin(heading) * 0.1, -1)
    states = torch.stack([x, y, heading, speed * torch.cos(heading), speed * torch.sin(heading)], -1)  # [S, A, 81, 5]
    valid = torch.rand(S, A, 81, generator=g) > 0.03
    size = torch.stack([torch.full((S, A), 4.5), torch.full((S, A), 2.0)], -1).double()
    boxes = torch.cat([states[:, :, POINTS, :2], size[:, :, None].expand(-1, -1, 16, -1),
                       states[:, :, POINTS, 2:3]], -1)
    box_valid = valid[:, :, POINTS] & valid[:, :, :1]
    scene = torch.arange(S).repeat_interleave(N)
    row = torch.stack([torch.randperm(A, generator=g)[:N] for _ in range(S)]).reshape(-1)
    gt = TargetGroundTruth(
        object_type=torch.randint(1, 4, (S * N,), generator=g), states=states[scene, row], valid=valid[scene, row],
        size=boxes[scene, row, :, 2:4], boxes=boxes, box_valid=box_valid, scene_index=scene, row=row,
    )
    future = states[scene, row, 1:, :2]  # [R, 80, 2]
    noise = torch.cumsum(torch.randn(S * N, 6, 80, 2, generator=g, dtype=torch.float64) * 0.15, dim=2)
    trajectory = (future[:, None] + noise).float()
    score = torch.rand(S * N, 6, generator=g)
    return trajectory, score, gt


def main() -> None:
    """Run the benchmark and write bench/results/metrics.json."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--scenes", type=int, default=44_000)
    parser.add_argument("--targets-per-scene", type=int, default=3)  # ~3.2 on the real split: 132k targets
    parser.add_argument("--objects", type=int, default=64)
    parser.add_argument("--chunk", type=int, default=256)
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "metrics.json"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    g = torch.Generator().manual_seed(0)
    metric = MotionMetrics()
    t_metric = t_data = 0.0
    done = 0
    while done < args.scenes:
        n = min(args.chunk, args.scenes - done)
        t0 = time.perf_counter()
        trajectory, score, gt = synthetic_chunk(n, args.targets_per_scene, args.objects, g)
        t1 = time.perf_counter()
        metric.update(trajectory, score, gt)
        t_metric += time.perf_counter() - t1
        t_data += t1 - t0
        done += n
    t0 = time.perf_counter()
    report = metric.compute()
    t_compute = time.perf_counter() - t0
    total = t_metric + t_compute
    result = {
        "scenes": args.scenes,
        "targets": args.scenes * args.targets_per_scene,
        "objects_per_scene": args.objects,
        "threads": torch.get_num_threads(),
        "update_seconds": round(t_metric, 2),
        "compute_seconds": round(t_compute, 2),
        "metric_seconds": round(total, 2),
        "synthetic_data_seconds": round(t_data, 2),
        "extrapolated_seconds_44k_scenes": round(total * 44_000 / args.scenes, 1),
        "target_seconds": 120,
        "meets_target": total * 44_000 / args.scenes < 120,
        "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "mAP_samples": int(sum(v["counts"]["mAP_samples"] for v in report["breakdowns"].values())),
        "average_soft_mAP": round(report["average"]["soft_mAP"], 4),
        "note": "machine shared by ~7 engineers on 2 cores: timings are noisy upper bounds",
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out, json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
