"""Endpoint NMS against a brute-force greedy reference; always exactly 6 outputs."""

from __future__ import annotations

import math

import pytest
import torch

from flows.model.nms import adaptive_threshold, nms


def _reference(traj, score, num_out, thr_min, thr_max, length_min, length_max):
    """Plain-Python greedy NMS for one target: returns the kept indices in order."""
    Q, T = len(traj), len(traj[0])
    order = sorted(range(Q), key=lambda i: -score[i])
    top = traj[order[0]]
    length = math.hypot(top[0][0], top[0][1]) + sum(
        math.hypot(top[s][0] - top[s - 1][0], top[s][1] - top[s - 1][1]) for s in range(1, T)
    )
    frac = min(1.0, max(0.0, (length - length_min) / (length_max - length_min)))
    thr = thr_min + (thr_max - thr_min) * frac
    kept = []
    for i in order:
        if len(kept) == num_out:
            break
        if all(math.dist(traj[i][-1], traj[j][-1]) >= thr for j in kept):
            kept.append(i)
    for i in order:  # pad with the best remaining
        if len(kept) == num_out:
            break
        if i not in kept:
            kept.append(i)
    return kept


# The last case is an ensemble-sized pool far from the origin: the regime where torch.cdist
# switches to its less exact product formula (above 25 points), which nms() must not depend on.
@pytest.mark.parametrize(("seed", "Q", "offset"), [(0, 24, 0.0), (1, 24, 0.0), (2, 24, 0.0), (3, 72, 600.0)])
def test_nms_matches_bruteforce(seed, Q, offset):
    g = torch.Generator().manual_seed(seed)
    B, N, T = 2, 3, 8
    # clustered endpoints so that suppression actually happens; varied lengths for the adaptive threshold
    centres = torch.randn(B, N, 4, 2, generator=g) * 6
    pick = torch.randint(0, 4, (B, N, Q), generator=g)
    end = torch.gather(centres, 2, pick[..., None].expand(-1, -1, -1, 2)) + torch.randn(B, N, Q, 2, generator=g) * 1.5
    scale = torch.rand(B, N, 1, 1, 1, generator=g) * 8
    frac = torch.linspace(0.1, 1.0, T)[:, None]
    traj = end[:, :, :, None, :] * frac * scale + offset
    score = torch.randn(B, N, Q, generator=g)
    out, prob, index = nms(traj, score, num_out=6, thr_min=2.5, thr_max=3.5, length_min=10.0, length_max=50.0)
    assert out.shape == (B, N, 6, T, 2) and prob.shape == (B, N, 6) and index.shape == (B, N, 6)
    suppressed_any = False
    for b in range(B):
        for n in range(N):
            ref = _reference(traj[b, n].tolist(), score[b, n].tolist(), 6, 2.5, 3.5, 10.0, 50.0)
            assert index[b, n].tolist() == ref
            greedy_order = sorted(range(Q), key=lambda i: -score[b, n, i].item())[:6]
            suppressed_any |= ref != greedy_order
            assert torch.equal(out[b, n], traj[b, n, ref])
            expected = torch.softmax(score[b, n, ref], 0)
            assert torch.allclose(prob[b, n], expected)
    assert suppressed_any, "test data should exercise suppression"


def test_nms_always_returns_six_even_when_one_survives():
    Q, T = 10, 5
    traj = torch.ones(1, 1, Q, T, 2)  # all endpoints identical: only the top survives
    score = torch.tensor([[[0.1, 0.9, 0.3, 0.5, 0.2, 0.8, 0.0, 0.7, 0.4, 0.6]]])
    out, prob, index = nms(traj, score)
    assert index[0, 0].tolist() == [1, 5, 7, 9, 3, 8]  # top, then best remaining in score order
    assert len(set(index[0, 0].tolist())) == 6
    assert torch.allclose(prob.sum(-1), torch.ones(1, 1))


def test_nms_threshold_adapts_to_length():
    T = 10
    frac = torch.linspace(0.1, 1.0, T)[:, None]
    for length, expect_suppressed in ((5.0, False), (60.0, True)):
        ends = torch.tensor([[length, 0.0], [length, 3.0]] + [[length + 20.0 * (i + 1), 50.0] for i in range(6)])
        traj = (ends[:, None, :] * frac)[None, None]
        score = torch.tensor([[[2.0, 1.0, 0.0, -1.0, -2.0, -3.0, -4.0, -5.0]]])
        _, _, index = nms(traj, score)
        assert (1 in index[0, 0, :5].tolist()) is not expect_suppressed  # 3 m apart: kept at 2.5 m, cut at 3.5 m
    top = torch.tensor([[3.0, 4.0], [6.0, 8.0]])[None]  # path length 10 m
    assert abs(adaptive_threshold(top, 2.5, 3.5, 10.0, 50.0).item() - 2.5) < 1e-6
    top = torch.tensor([[18.0, 24.0]])[None]  # 30 m: half-way
    assert abs(adaptive_threshold(top, 2.5, 3.5, 10.0, 50.0).item() - 3.0) < 1e-6


def test_nms_rejects_too_few_candidates():
    with pytest.raises(ValueError, match="num_out"):
        nms(torch.zeros(1, 1, 4, 3, 2), torch.zeros(1, 1, 4))
