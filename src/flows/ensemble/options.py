"""The ensemble file's aggregation choices and the defaults `flows ensemble` writes (torch-free: the CLI reads them)."""

from __future__ import annotations

AGGREGATIONS = ("nms", "cluster")
# What orders the pooled candidates (NMS picks / cluster seeds): each member's softmax of its
# selection logits, of its confidence logits, or "mix": the member's own selection order with the
# member's confidence masses as the values (its k-th choice gets its k-th largest mass), so members
# are compared on the calibrated head while each keeps its own ranking.
RANKINGS = ("selection", "confidence", "mix")
# What `flows ensemble` writes without flags (measured: docs/decisions.md, "Ensemble aggregation").
DEFAULT_AGGREGATION = "cluster"
DEFAULT_RANKING = "confidence"
# How members of one architecture run (same results): auto = stacked on CUDA, in chunks on CPU.
STACKING = ("auto", "always", "never")
DEFAULT_STACKING = "auto"
# Endpoint / trajectory distance (m) under which two members' candidates are one (merged before aggregation).
DEFAULT_MERGE_TOL = 1e-3


def options_problem(aggregation: str, ranking: str, stacking: str) -> str:
    """'' when the three choices are known; else the first unknown one, named with the expected values."""
    for what, value, choices in (("aggregation", aggregation, AGGREGATIONS), ("ranking", ranking, RANKINGS),
                                 ("stacking", stacking, STACKING)):
        if value not in choices:
            return f"ensemble {what}: expected one of {choices}, got {value!r}"
    return ""
