"""Members of one architecture as stacked parameters, run in one batched pass (torch.func vmap)."""

from __future__ import annotations

import copy
import warnings

import torch
from torch import nn
from torch.func import functional_call, stack_module_state, vmap

from flows.ensemble.aggregate import MemberCandidates
from flows.model.flows_model import FlowsModel
from flows.model.scene_geometry import SceneGeometry, scene_geometry

# vmap has no batching rule for CPU flash attention and loops over members for that one op
# (still correct); the warning would otherwise repeat on every batch.
_SDPA_FALLBACK = "There is a performance drop because we have not yet implemented the batching rule"


class CandidateHead(nn.Module):
    """FlowsModel up to the scored candidates (no NMS): encode once, anchors, field steps, scoring."""

    def __init__(self, model: FlowsModel) -> None:
        super().__init__()
        self.model = model

    def forward(
        self,
        batch: dict,
        steps: int = 1,
        tau: float = 0.0,
        generator: torch.Generator | None = None,
        geometry: SceneGeometry | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """-> candidates [B, N, Q, T, 2] metres (target frame), selection logits [B, N, Q], confidence logits [B, N, Q].

        `geometry`: the batch's weight-free neighbourhoods, shared by the members (None: computed here).
        """
        m = self.model
        ctx = m.encode(batch, geometry)  # the only encoder pass of this member for the batch
        base = m.base(ctx, tau, generator)
        cand = m.refine(base.anchors, base.mode, ctx, steps)
        conf, selection = m.score(cand, base.init_logit, ctx)
        return m.normalizer.denormalize(cand, batch["target_type"]), selection, conf


@torch.no_grad()
def member_candidates(
    model: FlowsModel,
    batch: dict,
    steps: int = 1,
    tau: float = 0.0,
    generator: torch.Generator | None = None,
    geometry: SceneGeometry | None = None,
) -> MemberCandidates:
    """One member's scored candidates for a batch (`geometry`: its shared neighbourhoods, or None)."""
    return MemberCandidates(*CandidateHead(model)(batch, steps, tau, generator, geometry))


class StackedMembers(nn.Module):
    """M FlowsModels with identical architecture; weights stacked on a leading member axis."""

    def __init__(self, models: list[FlowsModel]) -> None:
        super().__init__()
        if len(models) < 1:
            raise ValueError("StackedMembers: needs at least one model")
        heads = [CandidateHead(m) for m in models]
        params, buffers = stack_module_state(heads)  # {name: [M, ...]}
        self.num_members = len(models)
        self.geometry_key = models[0].geometry_key
        self.param_names = list(params)
        self.buffer_names = list(buffers)
        # Frozen parameters (not buffers) so `.to()`, `.parameters()` and device queries see them.
        self.stacked_params = nn.ParameterList(nn.Parameter(params[k].detach(), requires_grad=False) for k in self.param_names)
        for i, k in enumerate(self.buffer_names):
            self.register_buffer(f"stacked_buffer_{i}", buffers[k].detach())
        # Structure only (weights on the meta device); kept out of the module tree so .to() skips it.
        base = copy.deepcopy(heads[0]).to("meta").eval()
        self._base = [base]

    def _state(self) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        params = dict(zip(self.param_names, self.stacked_params, strict=True))
        buffers = {k: getattr(self, f"stacked_buffer_{i}") for i, k in enumerate(self.buffer_names)}
        return params, buffers

    def member_state_dict(self, i: int) -> dict[str, torch.Tensor]:
        """FlowsModel state dict of member i (persistent entries only, as FlowsModel.state_dict())."""
        params, buffers = self._state()
        full = {**params, **buffers}
        keys = self._base[0].model.state_dict().keys()
        return {k: full[f"model.{k}"][i].detach().clone() for k in keys}

    @torch.no_grad()
    def forward(
        self, batch: dict, steps: int = 1, tau: float = 0.0, geometry: SceneGeometry | None = None
    ) -> list[MemberCandidates]:
        """Every member's scored candidates from one vmapped pass (the batch itself is shared, not copied)."""
        base = self._base[0]
        base.train(self.training)
        params, buffers = self._state()
        if geometry is None:
            geometry = scene_geometry(batch, *self.geometry_key)

        def one(p: dict, b: dict) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
            # Batch and geometry are closed over: vmap treats them as unbatched, so weight-free
            # work is done once for all members.
            return functional_call(base, {**p, **b}, (batch, steps, tau, None, geometry), strict=True)

        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=_SDPA_FALLBACK)
            cand, selection, conf = vmap(one, randomness="different")(params, buffers)  # [M, B, N, Q, ...]
        return [MemberCandidates(cand[i], selection[i], conf[i]) for i in range(self.num_members)]
