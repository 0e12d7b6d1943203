"""Strict weight loading with one error listing every missing / unexpected key and shape difference."""

from __future__ import annotations

from pathlib import Path

import torch

from flows.checkpoint.errors import CheckpointError


def state_dict_mismatch(module: torch.nn.Module, state: dict[str, torch.Tensor]) -> str:
    """'' when `state` fits `module` exactly; else a listing of missing / unexpected keys and shape differences."""
    own = module.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    shapes = [f"{k}: checkpoint {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
              for k in sorted(set(own) & set(state)) if tuple(own[k].shape) != tuple(state[k].shape)]
    parts = []
    for title, items in (("missing keys", missing), ("unexpected keys", unexpected), ("shape differences", shapes)):
        if items:
            parts.append(f"{title} ({len(items)}):\n    " + "\n    ".join(items))
    return "\n  ".join(parts)


def load_state_dict_strict(module: torch.nn.Module, state: dict[str, torch.Tensor], path: Path | str, what: str = "module") -> None:
    """load_state_dict(strict) with one error listing every missing/unexpected key and shape difference."""
    problem = state_dict_mismatch(module, state)
    if problem:
        raise CheckpointError(f"{path}: weights do not fit the {what} built from its config:\n  {problem}")
    module.load_state_dict(state, strict=True)
