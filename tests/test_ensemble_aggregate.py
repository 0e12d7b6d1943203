"""Ensemble aggregation on plain tensors: normalisation, weighting, duplicate merging, pooled NMS, clustering."""

from __future__ import annotations

import pytest
import torch

from flows.ensemble.aggregate import (
    MemberCandidates,
    aggregate,
    merge_duplicates,
    normalize_weights,
    pool,
    ranking_scores,
    select_cluster,
    single_member,
)
from flows.ensemble.options import AGGREGATIONS, RANKINGS
from flows.model.nms import nms

T = 80


def _member(seed: int, B: int = 2, N: int = 3, Q: int = 6) -> MemberCandidates:
    g = torch.Generator().manual_seed(seed)
    # Straight lines with random speed and heading so endpoints are spread over tens of metres.
    speed = torch.rand(B, N, Q, 1, generator=g) * 15 + 1
    heading = (torch.rand(B, N, Q, 1, generator=g) - 0.5) * 1.5
    t = torch.arange(1, T + 1).float() / 10
    traj = torch.stack([speed * t * heading.cos(), speed * t * heading.sin()], -1)  # [B, N, Q, T, 2]
    return MemberCandidates(traj, torch.randn(B, N, Q, generator=g) * 2, torch.randn(B, N, Q, generator=g) * 2)


def _single_model(m: MemberCandidates, nms_args: dict | None = None) -> dict:
    """What FlowsModel.select does with one model's candidates (contracts §5)."""
    traj, _, index = nms(m.candidates, m.selection, **(nms_args or {}))
    return {"trajectory": traj, "score": torch.gather(m.confidence, 2, index).softmax(-1), "index": index}


def test_normalize_weights():
    assert torch.allclose(normalize_weights(None, 4), torch.full((4,), 0.25, dtype=torch.float64))
    assert torch.allclose(normalize_weights([1, 3], 2), torch.tensor([0.25, 0.75], dtype=torch.float64))
    with pytest.raises(ValueError, match="expected 3 values"):
        normalize_weights([1, 2], 3)
    with pytest.raises(ValueError, match="non-negative"):
        normalize_weights([1, -1], 2)
    with pytest.raises(ValueError, match="positive sum"):
        normalize_weights([0, 0], 2)


def test_pool_normalises_per_member_and_weights():
    a, b = _member(0), _member(1, Q=12)
    w = torch.tensor([0.3, 0.7], dtype=torch.float64)
    p = pool([a, b], w, ranking="selection")
    assert p.candidates.shape[2] == 18 and p.member.tolist() == [0] * 6 + [1] * 12
    assert torch.allclose(p.order[..., :6], 0.3 * a.selection.softmax(-1)) and torch.equal(p.selection, p.order)
    assert torch.allclose(p.mass[..., 6:], 0.7 * b.confidence.softmax(-1))
    # Scores of each target sum to 1 over the pool; each member contributes exactly its weight.
    assert torch.allclose(p.order.sum(-1), torch.ones(2, 3)) and torch.allclose(p.mass[..., :6].sum(-1), torch.full((2, 3), 0.3))
    # A member's logits are shift-invariant after its own softmax (calibration offsets do not matter).
    shifted = MemberCandidates(b.candidates, b.selection + 100.0, b.confidence - 50.0)
    q = pool([a, shifted], w, ranking="selection")
    assert torch.allclose(q.order, p.order, atol=1e-6) and torch.allclose(q.mass, p.mass, atol=1e-6)
    # Ranked by confidence: the order is the mass; the selection scores are kept alongside.
    c = pool([a, b], w, ranking="confidence")
    assert torch.equal(c.order, c.mass) and torch.equal(c.selection, p.selection) and torch.equal(c.mass, p.mass)


def test_mix_ranking_keeps_each_members_order_valued_by_its_confidence_masses():
    m = _member(14)
    mix, mass = ranking_scores(m, "mix"), m.confidence.softmax(-1)
    # Same order as the selection logits within the member ...
    assert torch.equal(mix.argsort(-1, descending=True), m.selection.argsort(-1, descending=True))
    # ... and the same values as the member's confidence masses, reassigned by that order.
    assert torch.allclose(mix.sort(-1).values, mass.sort(-1).values)
    assert torch.allclose(mix.sum(-1), torch.ones(2, 3))
    with pytest.raises(ValueError, match="ranking"):
        ranking_scores(m, "entropy")


def test_ensemble_of_one_equals_single_model_nms():
    m = _member(3)
    for nms_args in ({}, {"thr_min": 6.0, "thr_max": 9.0}):  # the second forces padding slots
        ref = _single_model(m, nms_args)
        out = aggregate([m], normalize_weights(None, 1), "nms", nms_args)
        assert torch.equal(out["index"], ref["index"])
        assert torch.equal(out["trajectory"], ref["trajectory"])
        assert torch.allclose(out["score"], ref["score"], atol=1e-6)


def test_ensemble_of_a_model_with_itself_equals_the_model():
    m = _member(4)
    for method in AGGREGATIONS:
        for ranking in RANKINGS:
            for args in ({}, {"thr_min": 6.0, "thr_max": 9.0}):
                ref = _single_model(m, args)
                one = aggregate([m], normalize_weights(None, 1), method, args, ranking=ranking)
                two = aggregate([m, m], normalize_weights(None, 2), method, args, ranking=ranking)
                three = aggregate([m, m, m], normalize_weights([1, 2, 3], 3), method, args, ranking=ranking)
                for other in (one, two, three):
                    assert torch.allclose(other["trajectory"], ref["trajectory"], atol=1e-5), (method, ranking, args)
                    assert torch.allclose(other["score"], ref["score"], atol=1e-6), (method, ranking, args)


def test_only_targets_where_the_members_coincide_get_the_single_model():
    a, b = _member(15), _member(16)
    # b is a copy of a (candidates to 1e-5 m, same scores) for target (0, 1) only: there the pool is one model.
    b.candidates[0, 1] = a.candidates[0, 1] + 1e-5
    b.selection[0, 1], b.confidence[0, 1] = a.selection[0, 1], a.confidence[0, 1]
    w = normalize_weights([1, 3], 2)
    single = single_member(merge_duplicates(pool([a, b], w)))
    assert single.tolist() == [[False, True, False], [False, False, False]]
    ref = _single_model(a)
    for method in AGGREGATIONS:
        for ranking in RANKINGS:
            out = aggregate([a, b], w, method, ranking=ranking)
            assert torch.allclose(out["trajectory"][0, 1], ref["trajectory"][0, 1], atol=1e-5), (method, ranking)
            assert torch.equal(out["index"][0, 1], ref["index"][0, 1]), (method, ranking)
            assert torch.allclose(out["score"][0, 1], ref["score"][0, 1], atol=1e-6), (method, ranking)
    # Everywhere else confidence ranking is in force: NMS's first pick is the largest pooled mass.
    out = aggregate([a, b], w, "nms", ranking="confidence")
    top = pool([a, b], w).mass.argmax(-1)
    assert torch.equal(out["index"][..., 0][~single], top[~single])
    assert not torch.equal(aggregate([a, b], w, "nms", ranking="selection")["index"][..., 0], out["index"][..., 0])


def test_merge_duplicates_conserves_mass_and_copies_the_representative():
    a, b = _member(5), _member(6)
    # Member c repeats a's candidate 2 and b's candidate 4 (to within 1e-5 m), the rest are new.
    c = _member(7)
    c.candidates[:, :, 0] = a.candidates[:, :, 2] + 1e-5
    c.candidates[:, :, 1] = b.candidates[:, :, 4]
    p = pool([a, b, c], normalize_weights(None, 3))
    m = merge_duplicates(p, tol=1e-3)
    assert torch.allclose(m.mass.sum(-1), p.mass.sum(-1)) and torch.allclose(m.order.clamp_min(0).sum(-1), p.order.sum(-1))
    # c's first two candidates are absorbed by a[2] (pool index 2) and b[4] (pool index 10).
    assert torch.allclose(m.mass[..., 2], p.mass[..., 2] + p.mass[..., 12])
    assert torch.allclose(m.mass[..., 10], p.mass[..., 10] + p.mass[..., 13])
    assert (m.mass[..., 12:14] == 0).all() and (m.order[..., 12:14] < 0).all()
    assert torch.equal(m.candidates[:, :, 12], m.candidates[:, :, 2])
    # Candidates of the same member are never merged, however close.
    d = _member(8)
    d.candidates[:, :, 1] = d.candidates[:, :, 0]
    md = merge_duplicates(pool([d], normalize_weights(None, 1)))
    assert torch.equal(md.mass, pool([d], normalize_weights(None, 1)).mass)


def test_merge_chains_to_the_first_member():
    a = _member(9)
    pooled = pool([a, a, a], normalize_weights(None, 3))
    m = merge_duplicates(pooled)
    assert torch.allclose(m.mass[..., :6], a.confidence.softmax(-1), atol=1e-6)
    assert (m.mass[..., 6:] == 0).all()


def test_weights_decide_between_disagreeing_members():
    a, b = _member(10), _member(11)
    top_a, top_b = a.selection.argmax(-1), 6 + b.selection.argmax(-1)  # pool indices of each member's best
    for wa, wb, top in ((0.9, 0.1, top_a), (0.1, 0.9, top_b)):
        out = aggregate([a, b], normalize_weights([wa, wb], 2), "nms", ranking="selection")
        assert torch.equal(out["index"][..., 0], top)
    conf_a, conf_b = a.confidence.argmax(-1), 6 + b.confidence.argmax(-1)
    for wa, wb, top in ((0.9, 0.1, conf_a), (0.1, 0.9, conf_b)):
        out = aggregate([a, b], normalize_weights([wa, wb], 2), "nms", ranking="confidence")
        assert torch.equal(out["index"][..., 0], top)
    # A zero-weight member carries no probability mass, wherever its candidates end up.
    for ranking in RANKINGS:
        out = aggregate([a, b], normalize_weights([1.0, 0.0], 2), "nms", ranking=ranking)
        from_b = out["index"] >= 6
        assert (out["score"][from_b] == 0).all()
        assert torch.equal(out["index"][..., 0], conf_a if ranking == "confidence" else top_a)


def _cluster_case() -> MemberCandidates:
    """One target, 8 candidates: 3 ending near (30, 0), 2 near (30, 20), 3 isolated."""
    t = torch.arange(1, T + 1).float() / T
    ends = torch.tensor([[30.0, 0.0], [30.5, 0.3], [29.6, -0.4], [30.0, 20.0], [30.4, 19.5],
                         [-20.0, 40.0], [10.0, -40.0], [60.0, 60.0]])
    traj = t[None, :, None] * ends[:, None, :]  # [8, T, 2]
    selection = torch.tensor([5.0, 1.0, 0.5, 4.0, 0.2, 0.1, 0.0, -0.1])
    confidence = torch.tensor([2.0, 1.0, 0.0, 1.5, 1.0, -1.0, -2.0, -3.0])
    return MemberCandidates(traj[None, None], selection[None, None], confidence[None, None])


def test_cluster_weighted_means_and_masses():
    m = _cluster_case()
    pooled = merge_duplicates(pool([m], normalize_weights(None, 1)))
    out = select_cluster(pooled)
    mass = m.confidence.softmax(-1)[0, 0]
    cand = m.candidates[0, 0]
    groups = [[0, 1, 2], [3, 4], [5], [6], [7]]  # seeds in selection order: 0, 3, 5, 6, 7
    for slot, g in enumerate(groups):
        w = mass[g]
        expected = (w[:, None, None] * cand[g]).sum(0) / w.sum()
        assert torch.allclose(out["trajectory"][0, 0, slot], expected, atol=1e-4)
    # Sixth slot pads with the best candidate that seeded nothing (index 1), with its own mass.
    assert out["index"][0, 0].tolist() == [0, 3, 5, 6, 7, 1]
    assert torch.allclose(out["trajectory"][0, 0, 5], cand[1])
    masses = torch.stack([mass[g].sum() for g in groups] + [mass[1]])
    assert torch.allclose(out["score"][0, 0], masses / masses.sum(), atol=1e-6)


def test_aggregate_outputs_shapes_and_probabilities():
    a, b = _member(12), _member(13, Q=12)
    for method in AGGREGATIONS:
        out = aggregate([a, b], normalize_weights([2, 1], 2), method)
        assert out["trajectory"].shape == (2, 3, 6, T, 2) and out["score"].shape == (2, 3, 6)
        assert torch.allclose(out["score"].sum(-1), torch.ones(2, 3), atol=1e-5)
        assert out["candidates"].shape == (2, 3, 18, T, 2)
        assert torch.allclose(out["candidate_score"].softmax(-1), pool([a, b], normalize_weights([2, 1], 2)).selection, atol=1e-6)
    with pytest.raises(ValueError, match="aggregation"):
        aggregate([a], normalize_weights(None, 1), "mean")
    with pytest.raises(ValueError, match="ranking"):
        aggregate([a], normalize_weights(None, 1), "nms", ranking="mean")


def test_merge_finds_copies_in_pools_of_more_than_25_candidates():
    """torch.cdist's product formula (used above 25 points) errs by ~0.4 m on such trajectories: copies must still merge."""
    a = _member(12, Q=12)
    a.candidates += torch.tensor([900.0, -400.0])  # far from the origin, where float32 products lose the most
    pooled = pool([a, a, a], normalize_weights(None, 3))  # P = 36
    m = merge_duplicates(pooled)
    assert torch.allclose(m.mass[..., :12], a.confidence.softmax(-1), atol=1e-6)
    assert (m.mass[..., 12:] == 0).all()
    # Just outside the tolerance (RMS 2e-3 m > 1e-3 m) nothing merges.
    b = MemberCandidates(a.candidates + 2e-3, a.selection, a.confidence)
    far = merge_duplicates(pool([a, b, a], normalize_weights(None, 3)))
    assert (far.mass[..., 12:24] > 0).all()


def test_target_mask_spares_padded_targets_the_duplicate_search():
    a = _member(13)
    pooled = pool([a, a], normalize_weights(None, 2))
    mask = torch.tensor([[True, False, True], [False, True, True]])
    m = merge_duplicates(pooled, target_mask=mask)
    assert (m.mass[mask][:, 6:] == 0).all()  # valid targets: the copy merged into member 0
    assert torch.equal(m.mass[~mask], pooled.mass[~mask])  # padded targets: left as they are
    out = aggregate([a, a], normalize_weights(None, 2), target_mask=mask)
    ref = _single_model(a)
    assert torch.allclose(out["trajectory"][mask], ref["trajectory"][mask], atol=1e-5)
