"""Hand-made cases, one per official rule of docs/womd_metrics.md."""

from __future__ import annotations

import math

import pytest
import torch
from metrics_scenes import gt_paths, lateral_shift, straight_gt

from flows.metrics import config as C
from flows.metrics.average_precision import average_precision
from flows.metrics.displacement import speed_scale_factor
from flows.metrics.motion_metrics import MotionMetrics
from flows.metrics.overlap import boxes_overlap, path_heading, top_mode_index
from flows.metrics.trajectory_type import classify_trajectory, map_bucket

STEPS = ("5", "9", "15")


def _report(trajectory, score, gt):
    metric = MotionMetrics()
    metric.update(trajectory, torch.as_tensor(score, dtype=torch.float64), gt)
    return metric.compute()


def _veh(report, step):
    return report["breakdowns"][f"TYPE_VEHICLE_{step}"]


def test_ties_put_false_positives_first():
    gt = straight_gt([12.0, 12.0])
    traj = gt_paths(gt, 1)
    traj[1, 0] += lateral_shift(gt, 5.0)[1]
    report = _report(traj, [[0.5], [0.5]], gt)
    for step in STEPS:
        # FP first: precision 0/1 then 1/2 at recall 0.5 -> AP 0.25 (TP first would give 0.5).
        assert _veh(report, step)["mAP"] == pytest.approx(0.25)
        assert _veh(report, step)["soft_mAP"] == pytest.approx(0.25)


def test_duplicate_matches_lower_map_but_not_soft_map():
    gt = straight_gt([12.0, 12.0])
    traj = gt_paths(gt, 2)
    traj[1, 1] += lateral_shift(gt, 10.0)[1]
    report = _report(traj, [[0.9, 0.8], [0.7, 0.1]], gt)
    for step in STEPS:
        v = _veh(report, step)
        assert v["mAP"] == pytest.approx(0.5 + 0.5 * 2 / 3, abs=1e-6)
        assert v["soft_mAP"] == pytest.approx(1.0)
        assert v["counts"]["mAP_samples"] == 4 and v["counts"]["soft_mAP_samples"] == 3
        assert v["soft_mAP"] > v["mAP"]


def test_invalid_gt_at_a_horizon_and_invalid_points():
    gt = straight_gt([12.0, 12.0])
    gt.valid[0, 61:] = False  # agent 0: GT invalid after track step 70 (8 s point invalid)
    gt.states[0, 61:, :2] = 1000.0  # garbage that must never be read
    gt.valid[1, 1:31] = False  # agent 1: invalid at every point up to 3 s
    traj = gt_paths(gt, 1) + lateral_shift(gt, 1.0)[:, None]
    traj[0, 0, 12:] = 1000.0  # matches the garbage, so reading it would lower the error
    report = _report(traj, [[1.0], [1.0]], gt)
    v3, v8 = _veh(report, 5), _veh(report, 15)
    assert v3["counts"]["minADE"] == 1 and v3["counts"]["minFDE"] == 1  # agent 1 has nothing at 3 s
    assert v3["counts"]["OverlapRate"] == 2  # overlap is always measured
    assert v8["counts"]["minADE"] == 2 and v8["counts"]["minFDE"] == 1 and v8["counts"]["MissRate"] == 1
    assert v8["counts"]["mAP_gt_trajectories"] == 1 and v8["counts"]["OverlapRate"] == 2
    # Invalid points are left out of the mean: every valid point is exactly 1 m off.
    assert v8["minADE"] == pytest.approx(1.0)
    assert v3["minADE"] == pytest.approx(1.0)


def test_overlap_uses_normalised_confidence_and_negative_scores_flip():
    other = torch.zeros(16, 5)
    other[:, 0], other[:, 1], other[:, 2], other[:, 3] = 60.0, -50.0, 4.0, 2.0  # a parked box
    gt = straight_gt([12.0], extra_boxes=other[None])
    traj = gt_paths(gt, 2)
    traj[0, 1, :, 0], traj[0, 1, :, 1] = torch.linspace(5, 80, 16, dtype=torch.float64), -50.0  # passes the box
    crossing_point = int(torch.argmin((traj[0, 1, :, 0] - 60).abs()))
    assert crossing_point > 9  # the box is reached only after 5 s
    neg = _report(traj, [[-0.1, -2.0]], gt)  # -2.0 / -2.1 is the larger normalised value
    pos = _report(traj, [[0.9, 0.1]], gt)
    assert [_veh(neg, s)["OverlapRate"] for s in STEPS] == [0.0, 0.0, 1.0]
    assert [_veh(pos, s)["OverlapRate"] for s in STEPS] == [0.0, 0.0, 0.0]
    assert top_mode_index(torch.tensor([[0.0, 0.0, 0.0]])).item() == 0  # zero sum: uniform, first arg-max


def test_agent_with_fewer_than_six_modes():
    gt = straight_gt([12.0, 3.0])
    traj = gt_paths(gt, 3) + torch.tensor([2.0, 0.5, 1.0], dtype=torch.float64)[None, :, None, None] * lateral_shift(
        gt, 1.0
    )[:, None]
    report = _report(traj, [[0.5, 0.3, 0.2], [0.5, 0.3, 0.2]], gt)
    for step in STEPS:
        v = _veh(report, step)
        assert v["minADE"] == pytest.approx(0.5) and v["minFDE"] == pytest.approx(0.5)
        assert v["counts"]["mAP_samples"] == 6


def test_modes_after_the_sixth_are_ignored():
    gt = straight_gt([12.0])
    traj = gt_paths(gt, 8)
    traj[:, :6] += lateral_shift(gt, 5.0)[:, None]  # modes 6 and 7 are perfect but must not count
    score = [[0.3, 0.2, 0.1, 0.1, 0.1, 0.1, 0.05, 0.05]]
    report = _report(traj, score, gt)
    first_six = _report(traj[:, :6], [score[0][:6]], gt)
    for step in STEPS:
        v = _veh(report, step)
        assert v["minADE"] == pytest.approx(5.0) and v["MissRate"] == 1.0 and v["mAP"] == 0.0
        for m in ("minADE", "minFDE", "MissRate", "OverlapRate", "mAP", "soft_mAP"):
            assert v[m] == pytest.approx(_veh(first_six, step)[m])


def test_speed_scaled_thresholds_in_the_gt_heading_frame():
    assert speed_scale_factor(torch.tensor([1.0, 1.4, 6.2, 11.0, 20.0])).tolist() == pytest.approx(
        [0.5, 0.5, 0.75, 1.0, 1.0]
    )
    # A slow pedestrian (scale 0.5) and a fast vehicle (scale 1.0), heading away from the x axis.
    gt = straight_gt([1.0, 12.0], headings=[0.7, -2.0], types=[2, 1])
    for shift, expected in ((0.4, [0.0, 0.0]), (0.6, [1.0, 0.0]), (1.1, [1.0, 1.0])):
        report = _report(gt_paths(gt, 1) + lateral_shift(gt, shift)[:, None], [[1.0], [1.0]], gt)
        got = [report["breakdowns"][f"TYPE_{t}_5"]["MissRate"] for t in ("PEDESTRIAN", "VEHICLE")]
        assert got == expected, shift
    # Longitudinal thresholds are twice the lateral ones: 1.9 m along the heading matches at 3 s.
    traj = gt_paths(gt, 1)
    h = gt.states[:, [5 * (i + 1) for i in range(16)], 2]
    traj[:, 0] += torch.stack([torch.cos(h), torch.sin(h)], -1) * 1.9
    report = _report(traj, [[1.0], [1.0]], gt)
    assert report["breakdowns"]["TYPE_VEHICLE_5"]["MissRate"] == 0.0
    assert report["breakdowns"]["TYPE_PEDESTRIAN_5"]["MissRate"] == 1.0  # 1.9 m > 0.5 * 2 m


def _classify_one(end_xy, end_heading, speed=10.0, start_heading=0.0, end_step=80):
    states = torch.zeros(1, 81, 5, dtype=torch.float64)
    valid = torch.zeros(1, 81, dtype=torch.bool)
    c, s = math.cos(start_heading), math.sin(start_heading)
    x, y = end_xy
    states[0, 0] = torch.tensor([0.0, 0.0, start_heading, speed * c, speed * s])
    states[0, end_step] = torch.tensor([c * x - s * y, s * x + c * y, start_heading + end_heading, speed, 0.0])
    valid[0, 0] = valid[0, end_step] = True
    return int(classify_trajectory(states, valid)[0])


@pytest.mark.parametrize("start_heading", [0.0, 2.0, -2.8])
def test_trajectory_classification_2024_rules(start_heading):
    k = dict(start_heading=start_heading)
    assert _classify_one((2.0, 0.0), 0.0, speed=1.0, **k) == C.STATIONARY
    assert _classify_one((2.9, 0.0), 0.0, speed=1.9, **k) == C.STATIONARY
    assert _classify_one((3.1, 0.0), 0.0, speed=1.9, **k) == C.STRAIGHT  # 3 m stationary limit (was 5 m)
    assert _classify_one((80.0, 2.4), 0.1, **k) == C.STRAIGHT
    assert _classify_one((80.0, 2.6), 0.1, **k) == C.STRAIGHT_LEFT  # 2.5 m straight limit (was 5 m)
    assert _classify_one((80.0, -3.0), -0.1, **k) == C.STRAIGHT_RIGHT
    assert _classify_one((30.0, 30.0), math.pi / 2, **k) == C.LEFT_TURN
    assert _classify_one((-0.5, 10.0), math.pi, **k) == C.LEFT_U_TURN  # dx < 0 (was -5 m)
    assert _classify_one((30.0, -30.0), -math.pi / 2, **k) == C.RIGHT_TURN
    assert _classify_one((30.0, -30.0), 0.6, **k) == C.RIGHT_TURN  # no heading_diff < -pi/6 requirement
    assert _classify_one((-0.5, -10.0), math.pi, **k) == C.RIGHT_U_TURN
    # Angle wrapping: a heading change of 2*pi - 0.2 is a change of -0.2.
    assert _classify_one((80.0, 0.0), 2 * math.pi - 0.2, **k) == C.STRAIGHT
    # The end is the last valid state, wherever it is.
    assert _classify_one((30.0, -30.0), -math.pi / 2, end_step=50, **k) == C.RIGHT_TURN


def test_classification_without_type_and_right_u_turn_merge():
    states = torch.zeros(2, 81, 5, dtype=torch.float64)
    valid = torch.ones(2, 81, dtype=torch.bool)
    valid[0, 0] = False  # no current state
    valid[1, 1:] = False  # no valid future
    assert classify_trajectory(states, valid).tolist() == [-1, -1]
    assert map_bucket(torch.arange(-1, 8)).tolist() == [-1, 0, 1, 2, 3, 4, 5, 7, 7]


def test_agent_without_type_gives_empty_pool_zero_map():
    gt = straight_gt([12.0])
    gt.valid[0, 0] = False
    report = _report(gt_paths(gt, 6), [[0.5, 0.1, 0.1, 0.1, 0.1, 0.1]], gt)
    v = _veh(report, 5)
    assert v["mAP"] == 0.0 and v["soft_mAP"] == 0.0 and v["counts"]["mAP_samples"] == 0
    assert v["minADE"] == 0.0 and v["MissRate"] == 0.0  # the other metrics still count this agent


def test_absent_breakdowns_and_averages_over_existing_ones():
    gt = straight_gt([12.0, 1.0], types=[1, 2])
    traj = gt_paths(gt, 1) + lateral_shift(gt, 0.7)[:, None]
    report = _report(traj, [[1.0], [1.0]], gt)
    assert set(report["breakdowns"]) == {f"TYPE_{t}_{s}" for t in ("VEHICLE", "PEDESTRIAN") for s in STEPS}
    assert all(v == -1.0 for k, e in report["op_breakdowns"].items() if "CYCLIST" in k for v in e.values())
    assert set(report["by_object_type"]) == {"TYPE_VEHICLE", "TYPE_PEDESTRIAN"}
    values = [v["MissRate"] for v in report["breakdowns"].values()]
    assert report["average"]["MissRate"] == pytest.approx(sum(values) / 6)
    # Slow pedestrian: 0.7 m lateral misses only the 3 s threshold (0.5 m; 0.9 m and 1.5 m later).
    assert report["by_object_type"]["TYPE_PEDESTRIAN"]["MissRate"] == pytest.approx(1 / 3)
    assert report["by_horizon"]["3s"]["MissRate"] == pytest.approx(0.5)


def test_pooling_raw_scores_across_updates():
    gt = straight_gt([12.0, 12.0, 12.0])
    traj = gt_paths(gt, 2)
    traj[:, 1] += lateral_shift(gt, 8.0)
    traj[1, 0] += lateral_shift(gt, 8.0)[1]
    score = torch.tensor([[0.9, 0.1], [0.8, 0.7], [0.2, 0.6]], dtype=torch.float64)
    whole = _report(traj, score, gt)
    metric = MotionMetrics()
    for rows in ([0], [1, 2]):
        part = straight_gt([12.0] * len(rows))
        part.states = gt.states[rows]
        part.size = gt.size[rows]
        part.boxes = gt.boxes[:, rows]
        metric.update(traj[rows], score[rows], part)
    split = metric.compute()
    assert split["breakdowns"] == whole["breakdowns"]


def _literal_ap(score, tp, num_traj):
    """The backward walk of the official ComputeMeanAveragePrecision, written literally."""
    pairs = sorted(zip(score, tp, strict=True), key=lambda p: (-p[0], p[1]))
    prec, rec, hits = [], [], 0
    for i, (_, t) in enumerate(pairs, start=1):
        hits += t
        prec.append(hits / i)
        rec.append(hits / num_traj)
    best, area = len(prec) - 1, 0.0
    for i in range(len(prec) - 2, -1, -1):
        if prec[i] > prec[best]:
            area += (rec[best] - rec[i]) * prec[best]
            best = i
    return area + rec[best] * prec[best]


def test_average_precision_matches_the_literal_backward_walk():
    g = torch.Generator().manual_seed(0)
    for trial in range(30):
        n = int(torch.randint(1, 40, (1,), generator=g))
        score = (torch.randint(0, 6, (n,), generator=g).float() / 5.0)  # many ties
        tp = torch.rand(n, generator=g) < 0.4
        num_traj = int(tp.sum()) + int(torch.randint(0, 3, (1,), generator=g))
        if num_traj == 0:
            continue
        expected = _literal_ap(score.tolist(), [int(x) for x in tp], num_traj)
        assert average_precision(score, tp, num_traj) == pytest.approx(expected, abs=1e-6), trial


def test_box_overlap_and_path_heading():
    box = torch.tensor([0.0, 0.0, 4.0, 2.0, 0.0], dtype=torch.float64)
    def ov(other):
        return bool(boxes_overlap(box, torch.tensor(other, dtype=torch.float64)))
    assert ov([3.9, 0.0, 4.0, 2.0, 0.0])
    assert not ov([4.0, 0.0, 4.0, 2.0, 0.0])  # edges touching: zero area
    assert not ov([4.05, 0.0, 4.0, 2.0, 0.0])
    assert ov([2.0 + 0.69, 1.0 + 0.69, 2.0, 2.0, math.pi / 4])  # corner of a rotated box dips in
    assert not ov([2.0 + 0.72, 1.0 + 0.72, 2.0, 2.0, math.pi / 4])
    assert not ov([0.0, 0.0, 0.0, 0.0, 0.0])  # invalid states have zero size
    assert not ov([0.0, 0.0, 3.0, 0.0, 0.0])
    assert ov([0.0, 0.0, 1.0, 1.0, 0.3])  # fully inside
    path = torch.tensor([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [1.0, 2.0]], dtype=torch.float64)
    assert path_heading(path).tolist() == pytest.approx([0.0, math.pi / 4, math.pi / 2, math.pi / 2])
