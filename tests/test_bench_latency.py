"""bench/latency.py: rerunning one real-size config keeps the others only when they measured the same code."""

from __future__ import annotations


def _report(commit: str, clean: bool, configs: dict, rounds: int = 3, baseline: str = "b" * 40) -> dict:
    return {"commit": {"commit": commit, "clean": clean}, "baseline_commit": baseline, "rounds": rounds,
            "configs": configs}


def test_merge_real_size_keeps_other_configs_of_the_same_clean_commit_only(bench_module):
    merge = bench_module("latency").merge_real_size
    paper, demo_old, demo_new = {"ms_per_scene_b16": 50.0}, {"ms_per_scene_b16": 9.0}, {"ms_per_scene_b16": 4.0}
    previous = _report("a" * 40, True, {"paper": paper, "demo": demo_old})
    merged = merge(previous, _report("a" * 40, True, {"demo": demo_new}))
    assert merged["configs"] == {"paper": paper, "demo": demo_new}
    assert previous["configs"]["demo"] is demo_old  # the previous report is not changed
    # other code, a dirty tree, another baseline or round count: the previous figures are dropped
    for new in (_report("c" * 40, True, {"demo": demo_new}), _report("a" * 40, False, {"demo": demo_new}),
                _report("a" * 40, True, {"demo": demo_new}, baseline="d" * 40),
                _report("a" * 40, True, {"demo": demo_new}, rounds=2)):
        assert merge(previous, new)["configs"] == {"demo": demo_new}
    assert merge(None, _report("a" * 40, True, {"demo": demo_new}))["configs"] == {"demo": demo_new}
