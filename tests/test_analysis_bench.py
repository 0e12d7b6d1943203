"""bench/paper.py helpers: seed aggregation, row means and the claim checks of issue 7."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="module")
def paper(bench_module):
    return bench_module("paper")


def _h(mAP, ade, rng=None, ade_range=0.0, red=None, cos=None, rough=None):
    h = {"mAP": mAP, "minADE": ade}
    if rng is not None:
        h.update(steps_mAP_range=rng, steps_mAP_best_minus_1=rng,
                 steps_minADE={1: ade, 2: ade * (1 + ade_range)})
    if red is not None:
        h.update(transport_reduction=red, transport_reduction_vs_min_q=red - 0.05)
    if cos is not None:
        h.update(cosine_t0_d1=cos, displacement_norm_ratio_t0_d1=0.9)
    if rough is not None:
        h.update(roughness=rough * 0.01, roughness_gt=0.01, roughness_ratio=rough)
    return h


def test_aggregate_mean_std(paper):
    agg = paper.aggregate([{"mAP": 0.1, "steps_mAP": {1: 0.1, 2: 0.3}}, {"mAP": 0.3, "steps_mAP": {1: 0.3, 2: 0.5}}])
    assert agg["mAP"]["mean"] == pytest.approx(0.2) and agg["mAP"]["std"] == pytest.approx(0.1) and agg["mAP"]["n"] == 2
    assert agg["steps_mAP"][2]["mean"] == pytest.approx(0.4)


def test_mean_rows_keeps_counts_and_keys(paper):
    rows = paper.mean_rows([[{"bin": "1-3", "targets": 5, "minADE": 1.0, "t": 0.25}],
                            [{"bin": "1-3", "targets": 5, "minADE": 3.0, "t": 0.25}]])
    assert rows == [{"bin": "1-3", "targets": 5, "minADE": 2.0, "t": 0.25}]


def test_claims_hold_and_fail(paper):
    def agg_of(runs):
        return {n: paper.aggregate([h]) for n, h in runs.items()}

    good = {"gaussian_cfm": paper.aggregate([_h(0.40, 0.60, 0.03)]),
            "anchors_only": paper.aggregate([_h(0.41, 0.62), _h(0.43, 0.60)]),
            "prior_only": paper.aggregate([_h(0.42, 0.59), _h(0.42, 0.59)]),
            "prior_field": paper.aggregate([_h(0.45, 0.57, 0.004, 0.01, red=0.36, cos=0.6, rough=1.2)] * 2)}
    assert [c["holds"] for c in paper.claims(good)] == [True] * 7
    # margins smaller than a seed std, a step range of 3 % minADE, Gaussian CFM too far and too good on mAP,
    # a weak cosine, jagged outputs, little transport reduction: every claim fails
    bad = {"gaussian_cfm": paper.aggregate([_h(0.46, 0.70, 0.003)]),
           "anchors_only": paper.aggregate([_h(0.40, 0.56), _h(0.46, 0.60)]),
           "prior_only": paper.aggregate([_h(0.451, 0.571), _h(0.451, 0.571)]),
           "prior_field": paper.aggregate([_h(0.45, 0.57, 0.004, 0.03, red=0.2, cos=0.3, rough=2.0)] * 2)}
    verdicts = paper.claims(bad)
    assert [c["holds"] for c in verdicts] == [False] * 7
    assert verdicts[1]["numbers"]["mAP_larger_seed_std"] == pytest.approx(0.03)  # anchors_only's two seeds 0.40 / 0.46


def test_sizes_scale_and_floor(paper):
    full, small = paper.sizes(1.0), paper.sizes(0.01)
    assert full["max_steps"] == paper.MAX_STEPS and small["max_steps"] == 20 and small["train_scenes"] == 32
    with pytest.raises(SystemExit):
        paper.sizes(0.0)
