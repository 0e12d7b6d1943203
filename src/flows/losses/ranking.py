"""Candidate ranking losses: Plackett-Luce NLL of the order by distance to GT, and the confidence CE."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def plackett_luce_nll(scores: torch.Tensor, dist: torch.Tensor, top_m: int | None = None) -> torch.Tensor:
    """-log P(order by ascending dist | scores) under Plackett-Luce, optionally only its first top_m choices.

    scores, dist [..., Q] -> [...]. P = prod_i exp(s_(i)) / sum_{j >= i} exp(s_(j)).
    """
    Q = scores.shape[-1]
    m = Q if top_m is None else min(int(top_m), Q)
    order = dist.argsort(dim=-1)
    s = torch.gather(scores, -1, order)
    # logsumexp over the not-yet-chosen suffix s_(i..Q)
    suffix = torch.logcumsumexp(s.flip(-1), dim=-1).flip(-1)
    return -(s - suffix)[..., :m].sum(-1)


def confidence_loss(conf_logit: torch.Tensor, dist: torch.Tensor) -> torch.Tensor:
    """Cross-entropy selecting the candidate nearest the ground truth. [..., Q] -> [...]."""
    target = dist.argmin(-1)
    return F.cross_entropy(conf_logit.reshape(-1, conf_logit.shape[-1]), target.reshape(-1), reduction="none").reshape(target.shape)
