"""The ensemble file on disk: members read from checkpoint files, saved atomically, loaded as a predictor.

Registers the `ensemble` checkpoint kind (flows.checkpoint.kinds)."""

from __future__ import annotations

import copy
import os
from collections import OrderedDict
from pathlib import Path
from typing import Any

import flows.module  # noqa: F401  (registers the training and inference kinds members are read from)
from flows.checkpoint.export import evaluation_weights, save_atomic, uses_ema
from flows.checkpoint.kinds import Predictor, load_predictor, register_kind
from flows.checkpoint.reading import checkpoint_kind, read_checkpoint
from flows.ensemble.ensemble_model import EnsembleModel
from flows.ensemble.members import ENSEMBLE_KIND, EnsembleError, Member, check_compatible
from flows.ensemble.module import EnsembleModule
from flows.ensemble.options import DEFAULT_MERGE_TOL
from flows.ensemble.payload import LEGACY_RANKING, build_payload, members_of


def read_members(path: str | os.PathLike) -> list[tuple[Member, float]]:
    """Members of one checkpoint file (training, inference or ensemble kind) with their weights (1 for a model)."""
    path = Path(path)
    ckpt = read_checkpoint(path)
    if checkpoint_kind(ckpt, path) == ENSEMBLE_KIND:
        # An ensemble given as a member contributes its members, each with its share of the weight.
        return members_of(ckpt, path)
    predictor = load_predictor(path)
    module = predictor.module
    hparams = {k: copy.deepcopy(v) for k, v in dict(module.hparams).items()}
    meta = {"kind": predictor.kind, "weights": "ema" if uses_ema(module) else "raw",
            "data_schema_version": predictor.meta.get("data_schema_version"),
            "global_step": predictor.meta.get("global_step")}
    return [(Member(str(path), hparams, evaluation_weights(module), dict(predictor.config or {}), meta), 1.0)]


def build_from_files(paths: list[str | os.PathLike], weights: list[float] | None = None, **kwargs: Any) -> dict[str, Any]:
    """Member checkpoint files (training, inference or ensemble kind) -> ensemble dict.

    An ensemble given as a member contributes its members, their weights scaled by its own weight."""
    if not paths:
        raise EnsembleError("ensemble: needs at least one member checkpoint")
    if weights is not None and len(weights) != len(paths):
        raise EnsembleError(f"ensemble --weights: expected {len(paths)} values (one per member file), got {len(weights)}")
    members, flat_w = [], []
    for i, path in enumerate(paths):
        file_w = 1.0 if weights is None else float(weights[i])
        for member, share in read_members(path):
            members.append(member)
            flat_w.append(file_w * share)
    return build_payload(members, flat_w, **kwargs)


def save_ensemble(payload: dict[str, Any], path: str | os.PathLike) -> Path:
    """torch.save to a temp file in the same directory, then rename (never half-written)."""
    return save_atomic(payload, path)


def architecture_groups(members: list[Member]) -> list[list[int]]:
    """Member indices grouped by identical architecture, in order of first appearance."""
    groups: OrderedDict[str, list[int]] = OrderedDict()
    for i, m in enumerate(members):
        groups.setdefault(m.architecture_key(), []).append(i)
    return list(groups.values())


def model_from_payload(ckpt: dict[str, Any], path: Path | str = "<ensemble>", stack: bool | None = None,
                       aggregation: str | None = None, ranking: str | None = None) -> EnsembleModel:
    """EnsembleModel of an ensemble dict; `stack` True / False forces stacking always / never (same results),
    None follows the file's `stacking` (files without it: auto); `aggregation` / `ranking` override the file's."""
    pairs = members_of(ckpt, path)
    members = [m for m, _ in pairs]
    models = [m.build() for m in members]
    check_compatible(members, models)  # a hand-edited file gets the same checks as `flows ensemble`
    agg = dict(ckpt["aggregation"])
    stacking = ckpt.get("stacking", "auto") if stack is None else ("always" if stack else "never")
    groups = architecture_groups(members) if stacking != "never" else None
    return EnsembleModel(models, [w for _, w in pairs], aggregation or agg.get("method", "nms"), agg.get("nms"),
                         float(agg.get("merge_tol", DEFAULT_MERGE_TOL)), groups, stacking,
                         ranking or agg.get("ranking", LEGACY_RANKING))


def load_ensemble(path: str | os.PathLike, stack: bool | None = None) -> EnsembleModule:
    """Ensemble file -> EnsembleModule in eval mode."""
    ckpt = read_checkpoint(path)
    return EnsembleModule(model_from_payload(ckpt, path, stack), ckpt["inference"]).eval()


def predictor_from_ensemble(ckpt: dict[str, Any], path: Path) -> Predictor:
    """The `ensemble` kind's loader (flows.checkpoint.kinds.load_predictor)."""
    module = EnsembleModule(model_from_payload(ckpt, path), ckpt["inference"])
    meta = {"members": [r["source"] for r in ckpt["members"]], "weights": list(ckpt["weights"]),
            "aggregation": dict(ckpt["aggregation"]), "data_schema_version": (ckpt.get("data_schema") or {}).get("data_schema_version")}
    return Predictor(module, dict(ckpt.get("config") or {}), ENSEMBLE_KIND, Path(path), ckpt.get("normalization"), meta)


register_kind(ENSEMBLE_KIND, predictor_from_ensemble)
