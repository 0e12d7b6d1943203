"""Ensemble members: read from checkpoints of any kind, rebuilt as FlowsModel, checked for a common data schema."""

from __future__ import annotations

import copy
import inspect
import json
from dataclasses import dataclass, field
from typing import Any

import torch

from flows.checkpoint.errors import CheckpointError
from flows.checkpoint.strict import load_state_dict_strict
from flows.model.displacement_field import DisplacementField
from flows.model.encoder import SceneEncoder
from flows.model.flows_model import OBJECTIVE_FIELD_KEYS, FlowsModel
from flows.model.normalizer import TYPE_NAMES
from flows.model.prior import LearnedPrior
from flows.model.scoring import ScoringHead

ENSEMBLE_KIND = "ensemble"


def _training_only_keys() -> frozenset[str]:
    """Model-config keys that cannot change an evaluation pass, derived from the code: the objective's keys
    in `model.field` and every part's dropout arguments (inactive in eval)."""
    parts = (SceneEncoder, LearnedPrior, DisplacementField, ScoringHead)
    dropout = {name for part in parts for name in inspect.signature(part).parameters if "dropout" in name}
    return frozenset(OBJECTIVE_FIELD_KEYS) | dropout


# Members differing only in these keys share one architecture.
_TRAIN_ONLY_KEYS = _training_only_keys()


class EnsembleError(CheckpointError):
    """Members that cannot form one ensemble (names the member files and the difference)."""


@dataclass
class Member:
    """One member as the ensemble file stores it: evaluation weights, resolved config, normalisation."""

    source: str  # the checkpoint file it came from
    hyper_parameters: dict[str, Any]  # FlowsModule arguments: model, loss, optim, inference, normalization
    state_dict: dict[str, torch.Tensor]  # FlowsModel weights used for evaluation (EMA when use_ema)
    config: dict[str, Any] = field(default_factory=dict)  # resolved run config
    meta: dict[str, Any] = field(default_factory=dict)  # kind, weights (ema/raw), data_schema_version, global_step

    @property
    def normalization(self) -> dict[str, Any] | None:
        """The train split manifest's `normalization` entry the member was trained with."""
        return self.hyper_parameters.get("normalization")

    def to_record(self) -> dict[str, Any]:
        """Plain dict for the ensemble file."""
        return {"source": self.source, "hyper_parameters": self.hyper_parameters, "state_dict": self.state_dict,
                "config": self.config, "meta": self.meta}

    @classmethod
    def from_record(cls, record: dict[str, Any], where: str) -> Member:
        """Inverse of to_record; `where` names the record in errors."""
        missing = {"source", "hyper_parameters", "state_dict"} - set(record)
        if missing:
            raise EnsembleError(f"{where}: member record lacks {sorted(missing)}")
        return cls(str(record["source"]), dict(record["hyper_parameters"]), dict(record["state_dict"]),
                   dict(record.get("config") or {}), dict(record.get("meta") or {}))

    def build(self) -> FlowsModel:
        """The member's FlowsModel with its weights, in eval mode."""
        hp = self.hyper_parameters
        if "model" not in hp:
            raise EnsembleError(f"member {self.source}: hyper_parameters lack 'model'")
        try:
            model = FlowsModel.build(copy.deepcopy(dict(hp["model"])), self.normalization)
        except (TypeError, ValueError) as e:
            raise EnsembleError(f"member {self.source}: its model config does not build ({e})") from e
        load_state_dict_strict(model, self.state_dict, self.source, what="member model")
        return model.eval()

    def architecture_key(self) -> str:
        """Equal keys <=> same modules and shapes (training-only settings and NMS ignored): can be stacked."""
        model = copy.deepcopy(dict(self.hyper_parameters["model"]))
        model.pop("nms", None)
        return json.dumps(_strip(model), sort_keys=True, default=str)


def _strip(cfg: Any) -> Any:
    if isinstance(cfg, dict):
        return {k: _strip(v) for k, v in cfg.items() if k not in _TRAIN_ONLY_KEYS}
    return cfg


def data_schema(member: Member, model: FlowsModel) -> dict[str, Any]:
    """What the member expects of a batch: data schema version (None when unrecorded), feature dims, future steps."""
    enc = model.encoder
    return {
        "data_schema_version": member.meta.get("data_schema_version"),
        "agent_feature_dim": int(enc.agent_polyline.in_dim),
        "map_feature_dim": int(enc.map_polyline.in_dim),
        "num_map_types": int(enc.num_map_types),
        "num_agent_types": int(enc.num_agent_types),
        "future_steps": int(model.future_steps),
    }


def schema_difference(a: dict[str, Any], b: dict[str, Any]) -> str:
    """'' when two data schemas agree; an unrecorded data_schema_version (None) agrees with any."""
    diffs = []
    for key in sorted(set(a) | set(b)):
        va, vb = a.get(key), b.get(key)
        if key == "data_schema_version" and (va is None or vb is None):
            continue
        if va != vb:
            diffs.append(f"{key} {vb!r} (expected {va!r})")
    return ", ".join(diffs)


def normalization_difference(a: dict[str, Any] | None, b: dict[str, Any] | None, tol: float = 1e-6) -> str:
    """'' when two manifest `normalization` entries agree (mean/std within tol relative); else the first difference."""
    if a is None or b is None:
        if a is None and b is None:
            return ""
        return "normalization statistics missing" if b is None else "normalization statistics present (expected none)"
    if list(a.get("types", [])) != list(b.get("types", [])):
        return f"normalization.types {list(b.get('types', []))} (expected {list(a.get('types', []))})"
    for key in ("mean", "std"):
        ta = torch.as_tensor(a[key], dtype=torch.float64)
        tb = torch.as_tensor(b[key], dtype=torch.float64)
        if ta.shape != tb.shape:
            return f"normalization.{key} shape {tuple(tb.shape)} (expected {tuple(ta.shape)})"
        err = (ta - tb).abs() / ta.abs().clamp_min(1.0)
        if bool((err > tol).any()):
            flat = int(err.argmax())
            t, step, c = torch.unravel_index(torch.tensor(flat), ta.shape) if ta.ndim == 3 else (0, 0, 0)
            name = TYPE_NAMES[int(t)] if ta.ndim == 3 and int(t) < len(TYPE_NAMES) else "?"
            return (f"normalization.{key} differs (largest at {name} step {int(step)} {'xy'[int(c)]}: "
                    f"{float(tb.flatten()[flat]):.6g} vs {float(ta.flatten()[flat]):.6g})")
    return ""


def check_compatible(members: list[Member], models: list[FlowsModel]) -> dict[str, Any]:
    """Raise EnsembleError naming the member and the difference unless every member shares the first one's
    data schema and normalisation statistics; returns the common schema."""
    if not members:
        raise EnsembleError("ensemble: needs at least one member")
    ref, ref_schema = members[0], data_schema(members[0], models[0])
    schema = dict(ref_schema)
    for member, model in zip(members[1:], models[1:], strict=True):
        diff = schema_difference(ref_schema, data_schema(member, model))
        if diff:
            raise EnsembleError(f"member {member.source}: data schema differs from member {ref.source}: {diff}")
        diff = normalization_difference(ref.normalization, member.normalization)
        if diff:
            raise EnsembleError(f"member {member.source}: {diff} relative to member {ref.source} "
                                "(members must be trained on the same prepared data)")
        if schema["data_schema_version"] is None:
            schema["data_schema_version"] = member.meta.get("data_schema_version")
    return schema
