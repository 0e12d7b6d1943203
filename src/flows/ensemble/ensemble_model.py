"""EnsembleModel: several FlowsModels behind FlowsModel's `predict(batch, steps, tau)` interface."""

from __future__ import annotations

import torch
from torch import nn

from flows.ensemble.aggregate import MemberCandidates, aggregate, normalize_weights
from flows.ensemble.options import DEFAULT_AGGREGATION, DEFAULT_MERGE_TOL, DEFAULT_RANKING, options_problem
from flows.ensemble.stacked import StackedMembers, member_candidates
from flows.model.flows_model import FlowsModel
from flows.model.scene_geometry import SceneGeometry


class EnsembleModel(nn.Module):
    """Members predict scored candidates (each encodes the scene once); pooled, ranked (`ranking`), then NMS or clustering to 6.

    `groups` partitions the member indices into members of identical architecture. `stacking`
    says how a group of several runs: "always" as one pass over stacked weights and the
    member-folded batch (StackedMembers), "never" member by member, "auto" stacked on CUDA and,
    on CPU, stacked in chunks whose folded batch holds at most `fold_scenes` scenes (member by
    member once a batch alone has that many; see `_auto_chunk`). Results agree to float rounding.
    The weight-free scene geometry is computed once per batch for all members in every form.
    """

    def __init__(
        self,
        models: list[FlowsModel],
        weights: list[float] | None = None,
        aggregation: str = DEFAULT_AGGREGATION,
        nms_args: dict | None = None,
        merge_tol: float = DEFAULT_MERGE_TOL,
        groups: list[list[int]] | None = None,
        stacking: str = "always",
        ranking: str = DEFAULT_RANKING,
        fold_scenes: int = 8,
    ) -> None:
        super().__init__()
        if not models:
            raise ValueError("EnsembleModel: needs at least one member")
        problem = options_problem(aggregation, ranking, stacking)
        if problem:
            raise ValueError(problem)
        M = len(models)
        groups = [[i] for i in range(M)] if groups is None else [list(g) for g in groups]
        if sorted(i for g in groups for i in g) != list(range(M)):
            raise ValueError(f"EnsembleModel: groups {groups} must partition the member indices 0..{M - 1}")
        self.num_members = M
        self.register_buffer("weights", normalize_weights(weights, M).float())  # [M]
        self.aggregation, self.ranking, self.merge_tol = aggregation, ranking, float(merge_tol)
        self.nms_args = dict(models[0].nms_args if nms_args is None else nms_args)
        self.future_steps = models[0].future_steps
        self.normalizer = models[0].normalizer  # every member has the same statistics (members.check_compatible)
        self.groups = groups
        self.stacking = stacking
        # Keys are group positions; an "always" stacked group keeps only its stacked weights, an
        # "auto" / "never" group its members (auto stacks them on first use on CUDA, cached).
        self.runners = nn.ModuleDict()
        for gi, g in enumerate(groups):
            if len(g) == 1:
                runner = models[g[0]].eval()
            elif stacking == "always":
                runner = StackedMembers([models[i] for i in g])
            else:
                runner = nn.ModuleList(models[i].eval() for i in g)
            self.runners[str(gi)] = runner
        self._stacked_cache: dict[tuple, tuple[torch.device, StackedMembers]] = {}  # not in the module tree
        self.fold_scenes = int(fold_scenes)
        self.num_candidates = sum(m.num_candidates for m in models)  # P pooled candidates per target

    def member_state_dicts(self) -> list[dict[str, torch.Tensor]]:
        """Each member's FlowsModel weights, in member order."""
        out: list[dict[str, torch.Tensor] | None] = [None] * self.num_members
        for gi, g in enumerate(self.groups):
            runner = self.runners[str(gi)]
            for j, i in enumerate(g):
                if isinstance(runner, StackedMembers):
                    out[i] = runner.member_state_dict(j)
                elif isinstance(runner, nn.ModuleList):
                    out[i] = {k: v.detach().clone() for k, v in runner[j].state_dict().items()}
                else:
                    out[i] = {k: v.detach().clone() for k, v in runner.state_dict().items()}
        return out  # type: ignore[return-value]

    def _auto_chunk(self, device: torch.device, batch_size: int, group_size: int) -> int:
        """Members per stacked pass under `stacking: auto` (1: member by member).

        CUDA: the whole group. CPU: as many as keep the member-folded batch within `fold_scenes`
        scenes: bench/ensemble.py measured the stacked pass ahead of the sequence on CPU while the
        folded batch is small (fewer ops, same work) and behind it beyond (larger activations).
        """
        if device.type == "cuda":
            return group_size
        return max(1, min(group_size, self.fold_scenes // max(1, batch_size)))

    def _stacked(self, key: tuple, members: list[FlowsModel], device: torch.device) -> StackedMembers:
        """The stacked form of some members of a group for `stacking: auto`, built on first use on this device."""
        cached = self._stacked_cache.get(key)
        if cached is None or cached[0] != device:
            cached = (device, StackedMembers(members).eval())
            self._stacked_cache[key] = cached
        return cached[1]

    def _runs(self, gi: int, batch_size: int) -> list[tuple[list[int], FlowsModel | StackedMembers]]:
        """How group gi runs on a batch: (member indices, one model or one stacked pass) in member order."""
        g, runner = self.groups[gi], self.runners[str(gi)]
        if not isinstance(runner, nn.ModuleList):  # one member, or stacked for good ("always")
            return [(g, runner)]
        device = next(runner[0].parameters()).device
        chunk = self._auto_chunk(device, batch_size, len(g)) if self.stacking == "auto" else 1  # "never": one by one
        runs = []
        for s in range(0, len(g), chunk):
            part = list(runner[s:s + chunk])
            runs.append((g[s:s + chunk], part[0] if len(part) == 1 else self._stacked((gi, s, s + len(part)), part, device)))
        return runs

    @torch.no_grad()
    def member_outputs(self, batch: dict, steps: int = 1, tau: float = 0.0,
                       generator: torch.Generator | None = None) -> list[MemberCandidates]:
        """Every member's scored candidates, in member order.

        The weight-free scene geometry (neighbour search, relative poses) is computed once per
        batch for all members whose encoders use the same neighbourhood sizes.
        """
        out: list[MemberCandidates | None] = [None] * self.num_members
        geometries: dict[tuple, SceneGeometry] = {}

        def geometry(runner: FlowsModel | StackedMembers) -> SceneGeometry:
            # one per neighbourhood sizes and, on CPU, per neighbour search (the members' model.cpu_kernels)
            key = (runner.geometry_key, runner.geometry_kernels)
            if key not in geometries:
                geometries[key] = runner.geometry(batch)
            return geometries[key]

        batch_size = int(batch["agent_mask"].shape[0])
        for gi in range(len(self.groups)):
            for indices, runner in self._runs(gi, batch_size):
                geo = geometry(runner)
                if isinstance(runner, StackedMembers):
                    outputs = runner(batch, steps, tau, geo)
                else:
                    outputs = [member_candidates(runner, batch, steps, tau, generator, geo)]
                for i, mc in zip(indices, outputs, strict=True):
                    out[i] = mc
        return out  # type: ignore[return-value]

    @torch.no_grad()
    def predict(self, batch: dict, steps: int = 1, tau: float = 0.0, generator: torch.Generator | None = None) -> dict:
        """Contracts §5: trajectory [B, N, 6, T, 2] metres (target frame), score [B, N, 6] (sum to 1),
        candidates [B, N, P, T, 2] (pooled, member order), candidate_score [B, N, P] (log weighted per-member softmax of the selection logits)."""
        members = self.member_outputs(batch, steps, tau, generator)
        return aggregate(members, self.weights, self.aggregation, self.nms_args, self.merge_tol, self.ranking,
                         batch["target_mask"])
