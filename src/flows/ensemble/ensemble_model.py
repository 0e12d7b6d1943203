"""EnsembleModel: several FlowsModels behind FlowsModel's `predict(batch, steps, tau)` interface."""

from __future__ import annotations

import torch
from torch import nn

from flows.ensemble.aggregate import AGGREGATIONS, MemberCandidates, aggregate, normalize_weights
from flows.ensemble.stacked import StackedMembers, member_candidates
from flows.model.flows_model import FlowsModel


class EnsembleModel(nn.Module):
    """Members predict scored candidates (each encodes the scene once); pooled, then NMS or clustering to 6.

    `groups` partitions the member indices: a group of several members with identical architecture
    runs as one vmapped pass over stacked weights; singleton groups run in sequence.
    """

    def __init__(
        self,
        models: list[FlowsModel],
        weights: list[float] | None = None,
        aggregation: str = "nms",
        nms_args: dict | None = None,
        merge_tol: float = 1e-3,
        groups: list[list[int]] | None = None,
    ) -> None:
        super().__init__()
        if not models:
            raise ValueError("EnsembleModel: needs at least one member")
        if aggregation not in AGGREGATIONS:
            raise ValueError(f"ensemble aggregation: expected one of {AGGREGATIONS}, got {aggregation!r}")
        M = len(models)
        groups = [[i] for i in range(M)] if groups is None else [list(g) for g in groups]
        if sorted(i for g in groups for i in g) != list(range(M)):
            raise ValueError(f"EnsembleModel: groups {groups} must partition the member indices 0..{M - 1}")
        self.num_members = M
        self.register_buffer("weights", normalize_weights(weights, M).float())  # [M]
        self.aggregation, self.merge_tol = aggregation, float(merge_tol)
        self.nms_args = dict(models[0].nms_args if nms_args is None else nms_args)
        self.future_steps = models[0].future_steps
        self.normalizer = models[0].normalizer  # every member has the same statistics (members.check_compatible)
        self.groups = groups
        # Keys are group positions; a stacked group keeps only its stacked weights.
        self.runners = nn.ModuleDict()
        for gi, g in enumerate(groups):
            runner = StackedMembers([models[i] for i in g]) if len(g) > 1 else models[g[0]].eval()
            self.runners[str(gi)] = runner
        self.num_candidates = sum(m.num_candidates for m in models)  # P pooled candidates per target

    def member_state_dicts(self) -> list[dict[str, torch.Tensor]]:
        """Each member's FlowsModel weights, in member order."""
        out: list[dict[str, torch.Tensor] | None] = [None] * self.num_members
        for gi, g in enumerate(self.groups):
            runner = self.runners[str(gi)]
            for j, i in enumerate(g):
                if isinstance(runner, StackedMembers):
                    out[i] = runner.member_state_dict(j)
                else:
                    out[i] = {k: v.detach().clone() for k, v in runner.state_dict().items()}
        return out  # type: ignore[return-value]

    @torch.no_grad()
    def member_outputs(self, batch: dict, steps: int = 1, tau: float = 0.0,
                       generator: torch.Generator | None = None) -> list[MemberCandidates]:
        """Every member's scored candidates, in member order."""
        out: list[MemberCandidates | None] = [None] * self.num_members
        for gi, g in enumerate(self.groups):
            runner = self.runners[str(gi)]
            if isinstance(runner, StackedMembers):
                for i, mc in zip(g, runner(batch, steps, tau), strict=True):
                    out[i] = mc
            else:
                out[g[0]] = member_candidates(runner, batch, steps, tau, generator)
        return out  # type: ignore[return-value]

    @torch.no_grad()
    def predict(self, batch: dict, steps: int = 1, tau: float = 0.0, generator: torch.Generator | None = None) -> dict:
        """Contracts §5: trajectory [B, N, 6, T, 2] metres (target frame), score [B, N, 6] (sum to 1),
        candidates [B, N, P, T, 2] (pooled, member order), candidate_score [B, N, P] (log weighted per-member softmax)."""
        members = self.member_outputs(batch, steps, tau, generator)
        return aggregate(members, self.weights, self.aggregation, self.nms_args, self.merge_tol)
