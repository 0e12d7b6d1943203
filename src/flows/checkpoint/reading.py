"""A checkpoint file -> its raw dict and its `kind`."""

from __future__ import annotations

import os
import pickle
from pathlib import Path
from typing import Any

import torch

from flows.checkpoint.errors import CheckpointError
from flows.io.checksum import ChecksumError, verify_checksum

INFERENCE_KIND = "inference"
TRAINING_KIND = "training"
INFERENCE_FORMAT_VERSION = 2
# Version 1 files were written before the displacement field's redesign (issue 17: candidate query
# identity, spline output, path memory, the trained step tokens saved with the weights).
FIELD_REDESIGN = ("written before the displacement field's redesign (candidate query identity, smooth spline "
                  "output, trained step tokens saved with the weights): its weights do not fit this code and its "
                  "field was queried on untrained step sizes; retrain it (same config) with this version")


def read_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """The raw checkpoint dict, with a clear error when the file is missing or not a checkpoint."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        verify_checksum(path)  # issue 13: a flipped byte is refused, never loaded
    except ChecksumError as e:
        raise CheckpointError(str(e)) from e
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
