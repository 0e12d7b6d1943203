"""The three official WOMD metric cases: every breakdown, count, average and per-object quantity."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from data_prep.scenarios import iter_scenarios
from flows.metrics import config as C
from flows.metrics.agent_stats import compute_agent_stats
from flows.metrics.ground_truth import from_scenarios
from flows.metrics.motion_metrics import MotionMetrics

CASES = ("gt_replicated", "const_velocity", "gt_noisy")
TOL = 1e-5


@pytest.fixture(scope="module")
def scenario(womd_sample_file):
    return [s for _, s in iter_scenarios(womd_sample_file)][0]


def _case(metric_cases_dir, name, gt):
    data = np.load(metric_cases_dir / f"{name}.npz")
    official = json.loads((metric_cases_dir / f"{name}.official.json").read_text())
    order = [list(data["object_id"]).index(i) for i in gt.object_id.tolist()]
    trajectory = torch.from_numpy(data["trajectory"][order]).double()
    score = torch.from_numpy(data["score"][order])
    return trajectory, score, official


@pytest.mark.parametrize("name", CASES)
def test_official_case_report(name, scenario, metric_cases_dir):
    gt = from_scenarios([scenario])
    trajectory, score, official = _case(metric_cases_dir, name, gt)
    metric = MotionMetrics()
    metric.update(trajectory, score, gt)
    report = metric.compute()
    assert set(report["breakdowns"]) == set(official["breakdowns"])
    for key, expected in official["breakdowns"].items():
        got = report["breakdowns"][key]
        assert got["counts"] == expected["counts"], key
        for m, value in expected.items():
            if m != "counts":
                assert got[m] == pytest.approx(value, abs=TOL), (key, m)
    for key, expected in official["op_breakdowns"].items():
        for m, value in expected.items():
            assert report["op_breakdowns"][key][m] == pytest.approx(value, abs=TOL), (key, m)
    for group in ("by_object_type", "by_horizon"):
        assert set(report[group]) == set(official[group])
        for key, expected in official[group].items():
            for m, value in expected.items():
                assert report[group][key][m] == pytest.approx(value, abs=TOL), (group, key, m)
    for m, value in official["average"].items():
        assert report["average"][m] == pytest.approx(value, abs=TOL), m


@pytest.mark.parametrize("name", CASES)
def test_official_case_per_object(name, scenario, metric_cases_dir):
    gt = from_scenarios([scenario])
    trajectory, score, official = _case(metric_cases_dir, name, gt)
    stats = compute_agent_stats(trajectory, score, gt)
    ids = gt.object_id.tolist()
    for obj in official["per_object"]:
        i = ids.index(obj["object_id"])
        assert C.TRAJECTORY_TYPE_NAMES[int(stats.trajectory_type[i])] == obj["trajectory_type"]
        assert C.TRAJECTORY_TYPE_NAMES[int(stats.bucket[i])] == obj["map_bucket"]
        assert float(stats.speed[i]) == pytest.approx(obj["current_speed"], abs=TOL)
        assert float(stats.speed_scale[i]) == pytest.approx(obj["speed_scale_factor"], abs=TOL)
        for s, step in enumerate(C.MEASUREMENT_STEPS):
            thr = obj["scaled_thresholds"][str(step)]
            assert float(stats.lateral_threshold[i, s]) == pytest.approx(thr["lateral"], abs=TOL)
            assert float(stats.longitudinal_threshold[i, s]) == pytest.approx(thr["longitudinal"], abs=TOL)
            assert not np.isnan(float(stats.min_fde[i, s])) == thr["gt_valid"]
        for mode in obj["recomputed_modes"]:
            k = mode["mode"]
            for s, step in enumerate(C.MEASUREMENT_STEPS):
                expected = mode[str(step)]
                if expected.get("lateral") is None:
                    assert not bool(stats.is_match[i, k, s])
                    continue
                assert float(stats.errors_lateral[i, k, s]) == pytest.approx(expected["lateral"], abs=TOL)
                assert float(stats.errors_longitudinal[i, k, s]) == pytest.approx(expected["longitudinal"], abs=TOL)
                assert bool(stats.is_match[i, k, s]) == expected["is_match"]
        for entry in obj["official_stats"]:
            s = C.MEASUREMENT_STEPS.index(entry["measurement_step"])
            for field, ours in (("min_ade", stats.min_ade), ("min_fde", stats.min_fde), ("miss_rate", stats.miss),
                                ("overlap_rate", stats.overlap)):
                acc = entry[field]
                value = float(ours[i, s])
                assert (0 if np.isnan(value) else 1) == acc["count"], field
                if acc["count"]:
                    assert value == pytest.approx(acc["total"], abs=TOL), field
            valid = stats.sample_valid[i, s]
            hard = [(float(c), bool(t)) for c, t in zip(stats.sample_score[i, s][valid], stats.sample_tp[i, s][valid], strict=True)]
            keep = valid & ~stats.sample_duplicate[i, s]
            soft = [(float(c), bool(t)) for c, t in zip(stats.sample_score[i, s][keep], stats.sample_tp[i, s][keep], strict=True)]
            for buckets, ours in (("map_buckets", hard), ("soft_map_buckets", soft)):
                official_samples = [tuple(x) for b in entry[buckets] for x in b["samples"]]
                assert len(official_samples) == len(ours)
                for (c0, t0), (c1, t1) in zip(official_samples, ours, strict=True):
                    assert c1 == pytest.approx(c0, abs=1e-6) and t0 == t1
                owners = [b["bucket"] for b in entry[buckets] if b["samples"]]
                assert owners == ([int(stats.bucket[i])] if ours else [])

