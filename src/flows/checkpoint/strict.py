"""Strict weight loading: a mismatch is one error line (how many keys are missing / unexpected / of another
shape, and the first of each)."""

from __future__ import annotations

from pathlib import Path

import torch

from flows.checkpoint.errors import CheckpointError


def mismatch_summary(own: dict[str, torch.Tensor], state: dict[str, torch.Tensor]) -> str:
    """'' when `state` fits `own` (names and shapes); else one line: counts and the first difference of each kind."""
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    shapes = [k for k in sorted(set(own) & set(state)) if tuple(own[k].shape) != tuple(state[k].shape)]
    parts = []
    if shapes:
        k = shapes[0]
        parts.append(f"{len(shapes)} shape differences, e.g. {k}: checkpoint {tuple(state[k].shape)} "
                     f"vs model {tuple(own[k].shape)}")
    if missing:
        parts.append(f"{len(missing)} missing keys, e.g. {missing[0]}")
    if unexpected:
        parts.append(f"{len(unexpected)} unexpected keys, e.g. {unexpected[0]}")
    return "; ".join(parts)


def load_state_dict_strict(module: torch.nn.Module, state: dict[str, torch.Tensor], path: Path | str, what: str = "module") -> None:
    """load_state_dict(strict); a mismatch is one CheckpointError line (counts and the first key of each kind)."""
    problem = mismatch_summary(module.state_dict(), state)
    if problem:
        raise CheckpointError(f"{path}: weights do not fit the {what} built from its config ({problem})")
    module.load_state_dict(state, strict=True)
