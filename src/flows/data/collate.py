"""Batching of scene samples: pad every token axis to the batch's maximum, with masks."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

# Keys padded along their first axis (agents, map segments, targets, all agents of the record).
_AGENT_KEYS = ("agent_pose", "agent_features", "agent_valid", "agent_type")
_MAP_KEYS = ("map_pose", "map_features", "map_point_valid", "map_type")
_TARGET_KEYS = ("target_index", "target_type", "target_future", "target_future_valid", "target_ids")
_GT_TARGET_KEYS = ("target_future", "target_future_valid", "target_current", "target_current_valid", "target_row")
_GT_AGENT_KEYS = ("box_future", "box_future_valid", "box_current_valid")


def _pad_stack(arrays: Sequence[np.ndarray], axes: int = 1) -> np.ndarray:
    """Stack arrays whose first `axes` dims vary, zero-padding each to the maximum."""
    first = arrays[0]
    lead = [max(a.shape[d] for a in arrays) for d in range(axes)]
    trail = first.shape[axes:]
    for a in arrays:
        if a.shape[axes:] != trail or a.dtype != first.dtype:
            raise ValueError(f"cannot batch arrays {a.dtype}{list(a.shape)} and {first.dtype}{list(first.shape)}")
    out = np.zeros((len(arrays), *lead, *trail), dtype=first.dtype)
    for b, a in enumerate(arrays):
        out[(b, *(slice(0, s) for s in a.shape[:axes]))] = a
    return out


def _mask(counts: Sequence[int]) -> torch.Tensor:
    """[B, max(counts)] bool, True for the first counts[b] entries of row b."""
    width = max(counts) if counts else 0
    return torch.arange(width)[None, :] < torch.as_tensor(counts, dtype=torch.long)[:, None]


def collate_scenes(samples: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """List of `scene_to_sample` outputs -> one batch of contracts section 4 (padding zeros, False masks)."""
    if not samples:
        raise ValueError("collate_scenes needs at least one sample")
    batch: dict[str, Any] = {}
    for key in _AGENT_KEYS + _TARGET_KEYS:
        batch[key] = torch.from_numpy(_pad_stack([s[key] for s in samples]))
    for key in _MAP_KEYS:
        # map_features / map_point_valid also pad the point axis (P may differ between datasets)
        axes = 2 if key in ("map_features", "map_point_valid") else 1
        batch[key] = torch.from_numpy(_pad_stack([s[key] for s in samples], axes=axes))
    batch["agent_mask"] = _mask([len(s["agent_pose"]) for s in samples])  # [B, A]
    batch["map_mask"] = _mask([len(s["map_pose"]) for s in samples])  # [B, M]
    batch["target_mask"] = _mask([len(s["target_index"]) for s in samples])  # [B, N]
    batch["origin"] = torch.from_numpy(np.stack([np.asarray(s["origin"], dtype=np.float64) for s in samples]))
    batch["scenario_id"] = [s["scenario_id"] for s in samples]
    gt: dict[str, torch.Tensor] = {}
    for key in _GT_TARGET_KEYS + _GT_AGENT_KEYS:
        gt[key] = torch.from_numpy(_pad_stack([s["gt"][key] for s in samples]))
    batch["gt"] = gt
    return batch


def select_scenes(batch: dict, scenes: torch.Tensor, num_scenes: int) -> dict:
    """The batch of the given scene rows [S] (repeats allowed): every per-scene tensor or list (leading dim num_scenes) is indexed."""
    rows = scenes.tolist()
    out = {}
    for key, value in batch.items():
        if torch.is_tensor(value) and value.dim() > 0 and value.shape[0] == num_scenes:
            out[key] = value.index_select(0, scenes.to(value.device))
        elif isinstance(value, (list, tuple)) and len(value) == num_scenes:
            out[key] = [value[i] for i in rows]
        else:
            out[key] = value
    return out
