"""Members of one architecture as stacked parameters, run in one pass over a member-folded batch."""

from __future__ import annotations

import copy

import torch
from torch import nn
from torch.func import stack_module_state

from flows.data.collate import select_scenes
from flows.ensemble.aggregate import MemberCandidates
from flows.ensemble.stacked_layers import STACKED_LAYERS, PerMember
from flows.model.flows_model import FlowsModel
from flows.model.prior import TemporalRefiner
from flows.model.scene_geometry import SceneGeometry

_PER_MEMBER = (TemporalRefiner,)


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
    cand, conf, selection = model.candidates(batch, steps, tau, generator, geometry)  # one encoder pass
    return MemberCandidates(cand, selection, conf)


class StackedMembers(nn.Module):
    """M FlowsModels with identical architecture run as one model over a member-folded batch.

    The batch is repeated M times along its leading axis (block m for member m); every leaf layer
    holds the M members' weights (flows.ensemble.stacked_layers) and applies weight m to block m,
    so each op runs once for all members. Weights are stacked with torch.func.stack_module_state.
    (A torch.func.vmap pass over the same stacked weights measured ~1.5x slower than running the
    members one by one on CPU: it decomposes linear and layer_norm into several ops each; docs/decisions.md.)
    """

    def __init__(self, models: list[FlowsModel]) -> None:
        super().__init__()
        if len(models) < 1:
            raise ValueError("StackedMembers: needs at least one model")
        self.num_members = len(models)
        self.geometry_key = models[0].geometry_key
        params, buffers = stack_module_state(models)  # {name: [M, ...]}
        template = copy.deepcopy(models[0]).eval()
        # Parts run member by member on their own blocks: the prior's temporal convolutions, whose
        # activations are large next to their op count (folding them only added copies).
        self._per_member = [name for name, m in template.named_modules() if isinstance(m, _PER_MEMBER)]
        for name in self._per_member:
            _set_submodule(template, name, PerMember([copy.deepcopy(m.get_submodule(name)) for m in models]))
        for name, module in list(template.named_modules()):
            layer = STACKED_LAYERS.get(type(module))
            if layer is not None and not self._in_per_member(name):
                _set_submodule(template, name, layer([m.get_submodule(name) for m in models]))
        # Parameters owned by composite modules (the prior's mode queries): stacked in place.
        self._stacked_names = set()
        for name, _ in list(template.named_parameters()):
            if self._in_per_member(name):
                continue
            owner_name, _, attr = name.rpartition(".")
            owner = template.get_submodule(owner_name)
            if not isinstance(owner, tuple(STACKED_LAYERS.values())):
                setattr(owner, attr, nn.Parameter(params[name].detach().clone(), requires_grad=False))
            self._stacked_names.add(name)
        # Buffers come from the architecture config (normaliser, sigma base): one copy for all.
        for name, value in buffers.items():
            same = (torch.allclose(value, value[:1].expand_as(value), rtol=1e-6, atol=1e-6)
                    if value.is_floating_point() else bool((value == value[:1]).all()))
            if not same:
                raise ValueError(f"StackedMembers: members differ in buffer {name!r}; they cannot be stacked")
        self.model = template

    def _in_per_member(self, name: str) -> bool:
        return any(name == p or name.startswith(p + ".") for p in self._per_member)

    def member_state_dict(self, i: int) -> dict[str, torch.Tensor]:
        """FlowsModel state dict of member i (persistent entries only, as FlowsModel.state_dict())."""
        out = {}
        for k, v in self.model.state_dict().items():
            if self._in_per_member(k):
                prefix = next(p for p in self._per_member if k.startswith(p + "."))
                member, _, rest = k[len(prefix) + len(".members."):].partition(".")
                if int(member) == i:
                    out[f"{prefix}.{rest}"] = v.detach().clone()
            else:
                out[k] = (v[i] if k in self._stacked_names else v).detach().clone()
        return out

    def geometry(self, batch: dict) -> SceneGeometry:
        """The members' shared scene geometry of a batch, by their encoder's neighbour search (FlowsModel.geometry)."""
        return self.model.geometry(batch)

    @property
    def geometry_kernels(self) -> str:
        """The members' `model.cpu_kernels` for the neighbour search (FlowsModel.geometry_kernels)."""
        return self.model.geometry_kernels

    @torch.no_grad()
    def forward(
        self, batch: dict, steps: int = 1, tau: float = 0.0, geometry: SceneGeometry | None = None
    ) -> list[MemberCandidates]:
        """Every member's scored candidates from one pass over the member-folded batch."""
        M = self.num_members
        if geometry is None:
            geometry = self.geometry(batch)
        B = batch["agent_mask"].shape[0]
        rows = torch.arange(B, device=batch["agent_mask"].device).repeat(M)  # scene b of member m at m * B + b
        folded, folded_geometry = select_scenes(batch, rows, B), geometry.select_scenes(rows)
        self.model.train(self.training)
        cand, conf, selection = self.model.candidates(folded, steps, tau, None, folded_geometry)  # [M * B, N, Q, ...]
        return [MemberCandidates(c, s, f) for c, s, f in zip(cand.chunk(M), selection.chunk(M), conf.chunk(M), strict=True)]


def _set_submodule(root: nn.Module, name: str, module: nn.Module) -> None:
    parent_name, _, attr = name.rpartition(".")
    setattr(root.get_submodule(parent_name), attr, module)
