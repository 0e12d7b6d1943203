"""The ensemble file (`kind: ensemble`): build from member checkpoints, save atomically, load as a predictor."""

from __future__ import annotations

import os
from collections import OrderedDict
from pathlib import Path
from typing import Any

import flows
from flows.ensemble.aggregate import normalize_weights
from flows.ensemble.ensemble_model import STACKING, EnsembleModel
from flows.ensemble.members import ENSEMBLE_KIND, EnsembleError, Member, check_compatible, read_members
from flows.ensemble.module import EnsembleModule
from flows.ensemble.options import AGGREGATIONS, DEFAULT_AGGREGATION, DEFAULT_RANKING, RANKINGS
from flows.io.checksum import save_with_checksum

FORMAT_VERSION = 1
_KEYS = ("format_version", "members", "weights", "aggregation", "inference")
# Files written before `aggregation.ranking` existed ranked the pool by the selection logits.
_LEGACY_RANKING = "selection"


def build_payload(
    members: list[Member],
    weights: list[float] | None = None,
    aggregation: str = DEFAULT_AGGREGATION,
    nms_args: dict | None = None,
    merge_tol: float = 1e-3,
    steps: int | None = None,
    tau: float | None = None,
    stacking: str = "auto",
    ranking: str = DEFAULT_RANKING,
) -> dict[str, Any]:
    """The ensemble file's dict; refuses incompatible members (EnsembleError naming member and difference)."""
    if aggregation not in AGGREGATIONS:
        raise EnsembleError(f"ensemble aggregation: expected one of {AGGREGATIONS}, got {aggregation!r}")
    if ranking not in RANKINGS:
        raise EnsembleError(f"ensemble ranking: expected one of {RANKINGS}, got {ranking!r}")
    if stacking not in STACKING:
        raise EnsembleError(f"ensemble stacking: expected one of {STACKING}, got {stacking!r}")
    try:
        w = normalize_weights(weights, len(members)).tolist()
    except ValueError as e:
        raise EnsembleError(str(e)) from e
    schema = check_compatible(members, [m.build() for m in members])
    first = members[0]
    inf = dict(first.hyper_parameters.get("inference") or {})
    if nms_args is None:
        nms_args = dict(first.hyper_parameters["model"].get("nms") or {})
    return {
        "kind": ENSEMBLE_KIND,
        "format_version": FORMAT_VERSION,
        "members": [m.to_record() for m in members],
        "weights": w,
        "aggregation": {"method": aggregation, "ranking": ranking, "nms": dict(nms_args), "merge_tol": float(merge_tol)},
        # How members of one architecture run (same results): auto = stacked on CUDA, in sequence on CPU.
        "stacking": stacking,
        "inference": {"steps": int(inf.get("steps", 1) if steps is None else steps),
                      "tau": float(inf.get("tau", 0.0) if tau is None else tau)},
        "data_schema": schema,
        "normalization": first.normalization,
        # The first member's resolved run config sizes the evaluation data loaders (data.*).
        "config": first.config,
        "created_by": f"flows {getattr(flows, '__version__', '?')}",
    }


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
    return save_with_checksum(payload, path)  # with the integrity trailer (flows.io.checksum)


def _check_payload(ckpt: dict[str, Any], path: Path | str) -> None:
    if ckpt.get("kind") != ENSEMBLE_KIND:
        raise EnsembleError(f"{path}: kind {ckpt.get('kind')!r}, expected {ENSEMBLE_KIND!r}")
    missing = [k for k in _KEYS if k not in ckpt]
    if missing:
        raise EnsembleError(f"{path}: ensemble file lacks {missing}")
    if ckpt["format_version"] != FORMAT_VERSION:
        raise EnsembleError(f"{path}: ensemble format_version {ckpt['format_version']!r}, this code reads {FORMAT_VERSION}")
    if ckpt.get("stacking", "auto") not in STACKING:
        raise EnsembleError(f"{path}: ensemble stacking {ckpt['stacking']!r}, expected one of {STACKING}")
    agg = ckpt["aggregation"] if isinstance(ckpt["aggregation"], dict) else {}
    if agg.get("method", "nms") not in AGGREGATIONS:
        raise EnsembleError(f"{path}: ensemble aggregation.method {agg.get('method')!r}, expected one of {AGGREGATIONS}")
    if agg.get("ranking", _LEGACY_RANKING) not in RANKINGS:
        raise EnsembleError(f"{path}: ensemble aggregation.ranking {agg.get('ranking')!r}, expected one of {RANKINGS}")
    if len(ckpt["weights"]) != len(ckpt["members"]) or not ckpt["members"]:
        raise EnsembleError(f"{path}: {len(ckpt['members'])} members but {len(ckpt['weights'])} weights")


def members_of(ckpt: dict[str, Any], path: Path | str) -> list[tuple[Member, float]]:
    """(member, normalised weight) pairs of an ensemble dict."""
    _check_payload(ckpt, path)
    return [(Member.from_record(r, f"{path} member {i}"), float(w))
            for i, (r, w) in enumerate(zip(ckpt["members"], ckpt["weights"], strict=True))]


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
                         float(agg.get("merge_tol", 1e-3)), groups, stacking,
                         ranking or agg.get("ranking", _LEGACY_RANKING))


def load_ensemble(path: str | os.PathLike, stack: bool | None = None) -> EnsembleModule:
    """Ensemble file -> EnsembleModule in eval mode."""
    from flows.inference import read_checkpoint

    ckpt = read_checkpoint(path)
    return EnsembleModule(model_from_payload(ckpt, path, stack), ckpt["inference"]).eval()


def predictor_from_ensemble(ckpt: dict[str, Any], path: Path):
    """The `ensemble` kind's loader for flows.inference.load_predictor."""
    from flows.inference import Predictor

    module = EnsembleModule(model_from_payload(ckpt, path), ckpt["inference"])
    meta = {"members": [r["source"] for r in ckpt["members"]], "weights": list(ckpt["weights"]),
            "aggregation": dict(ckpt["aggregation"]), "data_schema_version": (ckpt.get("data_schema") or {}).get("data_schema_version")}
    return Predictor(module, dict(ckpt.get("config") or {}), ENSEMBLE_KIND, Path(path), ckpt.get("normalization"), meta)
