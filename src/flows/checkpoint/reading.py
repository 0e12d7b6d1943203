"""A checkpoint file -> its raw dict and its `kind`."""

from __future__ import annotations

import os
import pickle
from pathlib import Path
from typing import Any

import torch

from flows.checkpoint.errors import CheckpointError

INFERENCE_KIND = "inference"
TRAINING_KIND = "training"
INFERENCE_FORMAT_VERSION = 1


def read_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """The raw checkpoint dict, with a clear error when the file is missing or not a checkpoint."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=False)
    except (RuntimeError, OSError, EOFError, ValueError, pickle.UnpicklingError) as e:
        raise CheckpointError(f"{path}: cannot be read as a torch checkpoint ({e})") from e
    if not isinstance(ckpt, dict):
        raise CheckpointError(f"{path}: expected a dict checkpoint, got {type(ckpt).__name__}")
    return ckpt


def checkpoint_kind(ckpt: dict[str, Any], path: Path | str = "?") -> str:
    """The file's `kind`; Lightning checkpoints without one count as `training`."""
    kind = ckpt.get("kind")
    if kind is None and "state_dict" in ckpt and "hyper_parameters" in ckpt:
        return TRAINING_KIND
    if kind is None:
        raise CheckpointError(f"{path}: no 'kind' field and not a Lightning checkpoint (keys: {sorted(ckpt)[:12]})")
    return str(kind)
