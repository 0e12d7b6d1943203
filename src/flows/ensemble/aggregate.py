"""Pooling of member candidates: per-member score normalisation, weighting, duplicate merging, NMS or clustering."""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch

from flows.ensemble.options import (
    AGGREGATIONS,
    DEFAULT_AGGREGATION,
    DEFAULT_MERGE_TOL,
    DEFAULT_RANKING,
    RANKINGS,
)
from flows.model.nms import (
    LENGTH_MAX,
    LENGTH_MIN,
    NUM_OUT,
    THR_MAX,
    THR_MIN,
    adaptive_threshold,
    nms,
    pairwise_sq_dist,
)

# Pooled order score of a candidate merged into another one: below every real (>= 0) score,
# above nms()'s "taken" sentinel, so it is only ever used as padding.
_MERGED = -1.0


@dataclass
class MemberCandidates:
    """One member's raw output for a batch (all target frame, metres)."""

    candidates: torch.Tensor  # [B, N, Q, T, 2]
    selection: torch.Tensor  # [B, N, Q] logits ordering the candidates (FlowsModel `candidate_score`)
    confidence: torch.Tensor  # [B, N, Q] logits giving the probabilities (FlowsModel `candidate_conf`)


@dataclass
class PooledCandidates:
    """Candidates of all members of each target, with weighted per-member-normalised scores."""

    candidates: torch.Tensor  # [B, N, P, T, 2], P = sum of the members' Q
    order: torch.Tensor  # [B, N, P] w_m * (per-member normalised ranking score, see RANKINGS): what NMS / clustering rank by
    mass: torch.Tensor  # [B, N, P] sum_m w_m softmax_Q(confidence_m): probability mass
    member: torch.Tensor  # [P] int, member of each pooled candidate
    selection: torch.Tensor  # [B, N, P] sum_m w_m softmax_Q(selection_m): each member's own order (= order for "selection")


def normalize_weights(weights: list[float] | None, num_members: int) -> torch.Tensor:
    """Member weights as a float tensor summing to 1 (uniform when None); refuses negative / wrong-length lists."""
    if num_members < 1:
        raise ValueError("ensemble: needs at least one member")
    if weights is None:
        return torch.full((num_members,), 1.0 / num_members, dtype=torch.float64)
    w = torch.as_tensor([float(x) for x in weights], dtype=torch.float64)
    if w.numel() != num_members:
        raise ValueError(f"ensemble weights: expected {num_members} values (one per member), got {w.numel()}")
    if not bool(torch.isfinite(w).all()) or bool((w < 0).any()) or float(w.sum()) <= 0:
        raise ValueError(f"ensemble weights: expected finite non-negative values with a positive sum, got {w.tolist()}")
    return w / w.sum()


def ranking_scores(m: MemberCandidates, ranking: str = DEFAULT_RANKING) -> torch.Tensor:
    """One member's normalised ranking score [B, N, Q] (sums to 1 over Q) under a RANKINGS choice."""
    if ranking == "selection":
        return m.selection.float().softmax(-1)
    mass = m.confidence.float().softmax(-1)
    if ranking == "confidence":
        return mass
    if ranking == "mix":
        # Monotone in the selection logits within the member (its own NMS order is unchanged),
        # valued by the member's sorted confidence masses (comparable across members).
        rank = m.selection.float().argsort(-1, descending=True)  # [B, N, Q] candidate of each rank
        return torch.zeros_like(mass).scatter_(-1, rank, mass.sort(-1, descending=True).values)
    raise ValueError(f"ensemble ranking: expected one of {RANKINGS}, got {ranking!r}")


def pool(members: list[MemberCandidates], weights: torch.Tensor, ranking: str = DEFAULT_RANKING) -> PooledCandidates:
    """Concatenates the members' candidates; each member's scores are normalised over its Q (RANKINGS), then weighted."""
    if len(members) != weights.numel():
        raise ValueError(f"pool: {len(members)} members but {weights.numel()} weights")
    cands, order, mass, member, selection = [], [], [], [], []
    for i, (m, w) in enumerate(zip(members, weights.tolist(), strict=True)):
        cands.append(m.candidates)
        # Normalising per member and target makes scores of differently calibrated members comparable.
        order.append(w * ranking_scores(m, ranking))
        mass.append(w * m.confidence.float().softmax(-1))
        selection.append(w * m.selection.float().softmax(-1))
        member.append(torch.full((m.candidates.shape[2],), i, dtype=torch.long, device=m.candidates.device))
    return PooledCandidates(torch.cat(cands, 2), torch.cat(order, -1), torch.cat(mass, -1), torch.cat(member),
                            torch.cat(selection, -1))


def merge_duplicates(pooled: PooledCandidates, tol: float = DEFAULT_MERGE_TOL, target_mask: torch.Tensor | None = None) -> PooledCandidates:
    """Candidates of different members within `tol` metres (RMS over the trajectory) become one.

    The later one gives its scores to the earlier one and takes its exact trajectory with the
    `_MERGED` order score: an exact copy is suppressed by NMS exactly when its representative
    is, and clusters with it, so agreeing members reinforce one hypothesis instead of spending
    the padding slots on copies (an ensemble of a model with itself equals the model).
    `target_mask` [B, N], if given, limits the search to valid targets.
    """
    cand = pooled.candidates
    B, N, P, T, _ = cand.shape
    member = pooled.member
    idx = torch.arange(P, device=cand.device)
    # i may join j only if j comes earlier and belongs to another (hence earlier) member.
    allowed = (idx[None, :] < idx[:, None]) & (member[None, :] != member[:, None])  # [P(i), P(j)]
    # RMS < tol needs the endpoints within tol * sqrt(T) (the endpoint is one of the T steps): a
    # 2-d test, cheap next to the [P, P] trajectory distances, which are then computed only for
    # the targets holding such a pair (1 % margin against rounding: the exact test decides).
    maybe = ((pairwise_sq_dist(cand[..., -1, :]) < 1.01 * tol * tol * T) & allowed).any(-1).any(-1)  # [B, N]
    if target_mask is not None:
        maybe = maybe & target_mask  # padded targets (all-zero candidates) are left as they are
    rows = maybe.nonzero(as_tuple=True)
    if rows[0].numel() == 0:
        return pooled  # no pair can be a duplicate: every candidate represents itself
    # Squared distances by the product formula in float64 (float32 would err by ~0.1 m^2 here).
    flat = cand[rows].reshape(-1, P, T * 2).double()  # [R, P, 2T]
    sq = flat.square().sum(-1)  # [R, P]
    dist2 = (sq[:, :, None] + sq[:, None, :] - 2.0 * torch.bmm(flat, flat.transpose(1, 2))).clamp_min(0.0)
    dup = torch.zeros(B, N, P, P, dtype=torch.bool, device=cand.device)
    dup[rows] = (dist2 < tol * tol * T) & allowed
    first = torch.where(dup, idx, P).min(-1).values  # [B, N, P], P where none
    rep = torch.where(first < P, first, idx.expand(B, N, P))
    # A representative may itself have joined an earlier member: each hop goes one member back.
    for _ in range(int(member.max()) if P else 0):
        rep = torch.gather(rep, 2, rep)
    is_rep = rep == idx
    order, selection = (torch.where(is_rep, torch.zeros_like(s).scatter_add_(2, rep, s), torch.full_like(s, _MERGED))
                        for s in (pooled.order, pooled.selection))
    mass = torch.zeros_like(pooled.mass).scatter_add_(2, rep, pooled.mass)
    mass = torch.where(is_rep, mass, torch.zeros_like(mass))
    cand = torch.gather(cand, 2, rep[..., None, None].expand(-1, -1, -1, T, 2))
    return PooledCandidates(cand, order, mass, member, selection)


def single_member(merged: PooledCandidates) -> torch.Tensor:
    """[B, N] bool: targets whose pool, after merge_duplicates, holds one member's candidates only.

    Candidates merge into earlier members, so member 0's are always representatives: a target is
    single-member when every candidate of the later members was merged into one of member 0's
    (every member predicted member 0's candidates, within the merge tolerance), or when there is
    only one member.
    """
    later = merged.member > 0  # [P]
    return ((merged.selection == _MERGED) | ~later).all(-1)


def _renormalize(mass: torch.Tensor) -> torch.Tensor:
    return mass / mass.sum(-1, keepdim=True).clamp_min(torch.finfo(mass.dtype).tiny)


def select_nms(pooled: PooledCandidates, nms_args: dict | None = None) -> dict:
    """The model's adaptive NMS over the pooled candidates, ranked by `order`; probabilities = kept mass renormalised."""
    traj, _, index = nms(pooled.candidates, pooled.order, **dict(nms_args or {}))
    score = _renormalize(torch.gather(pooled.mass, 2, index))
    return {"trajectory": traj, "score": score, "index": index}


def select_cluster(
    pooled: PooledCandidates,
    num_out: int = NUM_OUT,
    thr_min: float = THR_MIN,
    thr_max: float = THR_MAX,
    length_min: float = LENGTH_MIN,
    length_max: float = LENGTH_MAX,
) -> dict:
    """Score-weighted clustering of endpoints to num_out trajectories.

    Greedy, as NMS: the best unassigned candidate seeds a cluster of every unassigned candidate
    whose endpoint lies within the adaptive threshold of the seed's; the cluster's trajectory is
    the mass-weighted mean of its members' trajectories and its probability the summed mass.
    When fewer than num_out clusters form, the remaining slots take the best candidates that
    seeded nothing, each with its own mass (as NMS pads).
    """
    cand, order, mass = pooled.candidates, pooled.order, pooled.mass
    B, N, P, T, _ = cand.shape
    if P < num_out:
        raise ValueError(f"cluster: need at least num_out={num_out} candidates, got {P}")
    dist2 = pairwise_sq_dist(cand[..., -1, :])  # [B, N, P, P]
    top = torch.gather(cand, 2, order.argmax(-1)[..., None, None, None].expand(-1, -1, 1, T, 2)).squeeze(2)
    thr = adaptive_threshold(top, thr_min, thr_max, length_min, length_max)  # [B, N]
    close = dist2 < (thr * thr)[..., None, None]
    neg_inf = torch.finfo(order.dtype).min
    free = torch.ones_like(order, dtype=torch.bool)
    seeded = torch.zeros_like(order, dtype=torch.bool)
    weights, seeds = [], []
    for _ in range(num_out):
        seed_free = torch.where(free, order, neg_inf).argmax(-1)  # [B, N]
        seed_pad = torch.where(seeded, neg_inf, order).argmax(-1)
        has_free = free.any(-1)
        seed = torch.where(has_free, seed_free, seed_pad)
        seeded = seeded.scatter(-1, seed[..., None], True)
        near = torch.gather(close, 2, seed[..., None, None].expand(-1, -1, 1, P)).squeeze(2)  # [B, N, P]
        own = torch.nn.functional.one_hot(seed, P).bool()
        members = torch.where(has_free[..., None], near & free, own) | own
        weights.append(mass * members)  # [B, N, P]
        seeds.append(seed)
        free = free & ~members
    w = torch.stack(weights, 2)  # [B, N, num_out, P]
    seed = torch.stack(seeds, -1)  # [B, N, num_out]
    total = w.sum(-1)  # [B, N, num_out]
    # One contraction for all clusters instead of a [B, N, P, T, 2] product per cluster.
    mean = torch.einsum("bnkp,bnpx->bnkx", w, cand.reshape(B, N, P, T * 2).to(w.dtype)).reshape(B, N, num_out, T, 2)
    mean = mean / total.clamp_min(torch.finfo(w.dtype).tiny)[..., None, None]
    seed_traj = torch.gather(cand, 2, seed[..., None, None].expand(-1, -1, -1, T, 2))
    # A cluster without mass (all of it merged away) keeps its seed's trajectory.
    traj = torch.where((total > 0)[..., None, None], mean.to(cand.dtype), seed_traj)  # [B, N, num_out, T, 2]
    score = _renormalize(total)
    return {"trajectory": traj, "score": score, "index": seed}


def aggregate(
    members: list[MemberCandidates],
    weights: torch.Tensor,
    method: str = DEFAULT_AGGREGATION,
    nms_args: dict | None = None,
    merge_tol: float = DEFAULT_MERGE_TOL,
    ranking: str = DEFAULT_RANKING,
    target_mask: torch.Tensor | None = None,
) -> dict:
    """Members' candidates -> dict(trajectory [B, N, 6, T, 2], score [B, N, 6], index [B, N, 6] into the pool,
    candidates [B, N, P, T, 2], candidate_score / candidate_conf [B, N, P] (log of the weighted per-member
    softmax of the selection / confidence logits)).

    Where the members' candidates of a target coincide (single_member: an ensemble of one, or of a
    model with copies of itself) the target gets that model's own output, its NMS in its selection
    order: pooling one model's candidates adds nothing to it, so the ensemble must not change it
    (the aggregation and ranking choices decide only between members that differ). `target_mask`
    [B, N], if given, spares padded targets (all-zero candidates) the duplicate search.
    """
    if method not in AGGREGATIONS:
        raise ValueError(f"ensemble aggregation: expected one of {AGGREGATIONS}, got {method!r}")
    if ranking not in RANKINGS:
        raise ValueError(f"ensemble ranking: expected one of {RANKINGS}, got {ranking!r}")
    pooled = pool(members, weights.to(members[0].candidates.device), ranking)
    merged = merge_duplicates(pooled, merge_tol, target_mask)
    out = select_nms(merged, nms_args) if method == "nms" else select_cluster(merged, **dict(nms_args or {}))
    single = single_member(merged)  # [B, N]
    if target_mask is not None:
        single = single & target_mask
    if bool(single.any()):
        own = select_nms(replace(merged, order=merged.selection), nms_args)
        for key in ("trajectory", "score", "index"):
            mask = single.reshape(*single.shape, *([1] * (out[key].dim() - 2)))
            out[key] = torch.where(mask, own[key], out[key])
    out["score"] = out["score"].to(members[0].confidence.dtype)
    # As FlowsModel's (contracts §5): candidate_score the selection logits (whatever ranked the pool), candidate_conf the confidences.
    out.update(candidates=pooled.candidates, candidate_score=_log(pooled.selection), candidate_conf=_log(pooled.mass))
    return out


def _log(p: torch.Tensor) -> torch.Tensor:
    # Finite even for a zero-weight member, so downstream softmaxes never meet -inf - -inf.
    return p.clamp_min(torch.finfo(p.dtype).tiny).log()
