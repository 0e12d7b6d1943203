"""The ensemble file's dict (`kind: ensemble`, format version 1): built from members, checked, read back."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import flows
from flows.ensemble.aggregate import normalize_weights
from flows.ensemble.members import ENSEMBLE_KIND, EnsembleError, Member, check_compatible
from flows.ensemble.options import (
    AGGREGATIONS,
    DEFAULT_AGGREGATION,
    DEFAULT_MERGE_TOL,
    DEFAULT_RANKING,
    DEFAULT_STACKING,
    RANKINGS,
    STACKING,
    options_problem,
)

FORMAT_VERSION = 1
_KEYS = ("format_version", "members", "weights", "aggregation", "inference")
# Files written before `aggregation.ranking` existed ranked the pool by the selection logits.
LEGACY_RANKING = "selection"


def build_payload(
    members: list[Member],
    weights: list[float] | None = None,
    aggregation: str = DEFAULT_AGGREGATION,
    nms_args: dict | None = None,
    merge_tol: float = DEFAULT_MERGE_TOL,
    steps: int | None = None,
    tau: float | None = None,
    stacking: str = DEFAULT_STACKING,
    ranking: str = DEFAULT_RANKING,
) -> dict[str, Any]:
    """The ensemble file's dict; refuses incompatible members (EnsembleError naming member and difference)."""
    problem = options_problem(aggregation, ranking, stacking)
    if problem:
        raise EnsembleError(problem)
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


def check_payload(ckpt: dict[str, Any], path: Path | str) -> None:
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
    if agg.get("ranking", LEGACY_RANKING) not in RANKINGS:
        raise EnsembleError(f"{path}: ensemble aggregation.ranking {agg.get('ranking')!r}, expected one of {RANKINGS}")
    if len(ckpt["weights"]) != len(ckpt["members"]) or not ckpt["members"]:
        raise EnsembleError(f"{path}: {len(ckpt['members'])} members but {len(ckpt['weights'])} weights")


def members_of(ckpt: dict[str, Any], path: Path | str) -> list[tuple[Member, float]]:
    """(member, normalised weight) pairs of an ensemble dict."""
    check_payload(ckpt, path)
    return [(Member.from_record(r, f"{path} member {i}"), float(w))
            for i, (r, w) in enumerate(zip(ckpt["members"], ckpt["weights"], strict=True))]
