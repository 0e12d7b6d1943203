"""MotionMetrics over 2 gloo ranks (CPU) equals the single-process result: sums summed, samples gathered."""

from __future__ import annotations

import os
import socket

import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from metrics_scenes import gt_paths, straight_gt

from flows.metrics.ground_truth import TargetGroundTruth
from flows.metrics.motion_metrics import MotionMetrics


def _data():
    g = torch.Generator().manual_seed(3)
    speeds = torch.rand(7, generator=g) * 14
    gt = straight_gt(speeds.tolist(), headings=(torch.rand(7, generator=g) * 6 - 3).tolist(),
                     types=[1, 2, 1, 3, 1, 2, 1])
    traj = gt_paths(gt, 6) + torch.randn(7, 6, 16, 2, generator=g, dtype=torch.float64) * 1.5
    score = torch.rand(7, 6, generator=g, dtype=torch.float64)
    return gt, traj, score


def _part(gt: TargetGroundTruth, rows: list[int]) -> TargetGroundTruth:
    return TargetGroundTruth(
        object_type=gt.object_type[rows], states=gt.states[rows], valid=gt.valid[rows], size=gt.size[rows],
        boxes=gt.boxes, box_valid=gt.box_valid, scene_index=gt.scene_index[rows], row=gt.row[rows],
    )


def _worker(rank: int, world: int, port: int, queue) -> None:
    os.environ["MASTER_ADDR"] = "127.0.0.1"
    os.environ["MASTER_PORT"] = str(port)
    torch.set_num_threads(1)
    dist.init_process_group("gloo", rank=rank, world_size=world)
    try:
        gt, traj, score = _data()
        rows = [0, 1, 2] if rank == 0 else [3, 4, 5, 6]  # uneven sample counts across ranks
        metric = MotionMetrics()
        metric.update(traj[rows], score[rows], _part(gt, rows))
        report = metric.compute()
        if rank == 0:
            queue.put(report)
    finally:
        dist.destroy_process_group()


def test_two_rank_gloo_equals_single_process():
    gt, traj, score = _data()
    single = MotionMetrics()
    single.update(traj, score, gt)
    expected = single.compute()
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ctx = mp.get_context("spawn")
    queue = ctx.SimpleQueue()
    mp.start_processes(_worker, args=(2, port, queue), nprocs=2, join=True, start_method="spawn")
    got = queue.get()
    assert got["breakdowns"].keys() == expected["breakdowns"].keys()
    for key, entry in expected["breakdowns"].items():
        assert got["breakdowns"][key]["counts"] == entry["counts"]
        for m, v in entry.items():
            if m != "counts":
                assert abs(got["breakdowns"][key][m] - v) < 1e-12, (key, m)
    assert any(0 < e["mAP"] < 1 for e in expected["breakdowns"].values())  # a non-trivial case
