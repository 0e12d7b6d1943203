"""Metric ground truth: the evaluated targets' GT and every object's boxes, from protos or batches."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, fields

import numpy as np
import torch

from flows.metrics import config as C

# Track steps read for the other objects' boxes: the current step and the 2 Hz points.
BOX_STEPS = [C.point_track_step(i) for i in range(C.NUM_PREDICTION_POINTS)]


@dataclass
class TargetGroundTruth:
    """GT of R evaluated targets in S scenes, all in one frame (global or scene)."""

    object_type: torch.Tensor  # [R] int64 WOMD codes
    states: torch.Tensor  # [R, 81, 5] float64 x, y, heading, vx, vy at track steps 10..90
    valid: torch.Tensor  # [R, 81] bool
    size: torch.Tensor  # [R, 16, 2] own GT length, width at the 2 Hz steps (even where invalid)
    boxes: torch.Tensor  # [S, A, 16, 5] x, y, length, width, heading of every object at the 2 Hz steps
    box_valid: torch.Tensor  # [S, A, 16] bool: valid at that step and at the current step
    scene_index: torch.Tensor  # [R] int64 scene of each target
    row: torch.Tensor  # [R] int64 the target's own row in `boxes` (-1 if absent)
    scenario_ids: list[str] = field(default_factory=list)  # [S]
    object_id: torch.Tensor | None = None  # [R] int64 Track.id

    def to(self, device: torch.device | str) -> TargetGroundTruth:
        """Copy of every tensor on `device`."""
        values = {}
        for f in fields(self):
            value = getattr(self, f.name)
            values[f.name] = value.to(device) if isinstance(value, torch.Tensor) else value
        return TargetGroundTruth(**values)


def _track_array(track, steps: Sequence[int]) -> np.ndarray:
    """[len(steps), 8] x, y, heading, vx, vy, length, width, valid of a Track at `steps`."""
    out = np.zeros((len(steps), 8), dtype=np.float64)
    for i, step in enumerate(steps):
        s = track.states[step]
        out[i] = (s.center_x, s.center_y, s.heading, s.velocity_x, s.velocity_y, s.length, s.width, s.valid)
    return out


def from_scenarios(scenarios: Sequence, official_float32: bool = True) -> TargetGroundTruth:
    """GT of the tracks_to_predict of Scenario protos, in the global frame.

    With `official_float32` the states are rounded to float32 first, as the official op receives
    them (its GT tensors are float32); the metric arithmetic itself is float64 either way.
    """
    num_steps = C.CURRENT_STEP + C.NUM_FUTURE_STEPS + 1
    target_steps = list(range(C.CURRENT_STEP, num_steps))
    box_steps = [C.CURRENT_STEP, *BOX_STEPS]
    per_scene_boxes, targets, scene_index, rows, object_ids, types = [], [], [], [], [], []
    for s_idx, scenario in enumerate(scenarios):
        tracks = scenario.tracks
        for required in scenario.tracks_to_predict:
            if not 0 <= required.track_index < len(tracks):
                raise ValueError(
                    f"scenario {scenario.scenario_id}: tracks_to_predict index {required.track_index} "
                    f"outside its {len(tracks)} tracks"
                )
        for track in tracks:
            if len(track.states) != num_steps:
                raise ValueError(
                    f"scenario {scenario.scenario_id}: track {track.id} has {len(track.states)} states, "
                    f"expected {num_steps}"
                )
        per_scene_boxes.append(np.stack([_track_array(t, box_steps) for t in tracks]) if len(tracks) else
                               np.zeros((0, len(box_steps), 8)))
        for required in scenario.tracks_to_predict:
            track = tracks[required.track_index]
            targets.append(_track_array(track, target_steps))
            scene_index.append(s_idx)
            rows.append(required.track_index)
            object_ids.append(track.id)
            types.append(track.object_type)
    max_rows = max([b.shape[0] for b in per_scene_boxes], default=0)
    box_data = np.zeros((len(per_scene_boxes), max_rows, len(box_steps), 8), dtype=np.float64)
    for i, b in enumerate(per_scene_boxes):
        box_data[i, : b.shape[0]] = b
    target_data = np.stack(targets) if targets else np.zeros((0, len(target_steps), 8))
    if official_float32:
        box_data[..., :7] = box_data[..., :7].astype(np.float32)
        target_data[..., :7] = target_data[..., :7].astype(np.float32)
    box_valid = (box_data[..., 1:, 7] > 0) & (box_data[..., :1, 7] > 0)
    point_rows = [C.STEPS_PER_POINT * (i + 1) for i in range(C.NUM_PREDICTION_POINTS)]
    scene_idx = torch.tensor(scene_index, dtype=torch.int64)
    row = torch.tensor(rows, dtype=torch.int64)
    boxes = torch.from_numpy(box_data[..., 1:, [0, 1, 5, 6, 2]].copy())
    return TargetGroundTruth(
        object_type=torch.tensor(types, dtype=torch.int64),
        states=torch.from_numpy(target_data[..., :5].copy()),
        valid=torch.from_numpy(target_data[..., 7] > 0),
        size=torch.from_numpy(target_data[:, point_rows][..., 5:7].copy()),
        boxes=boxes,
        box_valid=torch.from_numpy(box_valid),
        scene_index=scene_idx,
        row=row,
        scenario_ids=[s.scenario_id for s in scenarios],
        object_id=torch.tensor(object_ids, dtype=torch.int64),
    )


def from_batch(batch: dict) -> TargetGroundTruth:
    """GT of the valid targets of a collated batch (`gt` sub-dict, scene frame; contracts section 4).

    Targets are taken in (scene, target) order of `batch["target_mask"]`.
    """
    gt = batch["gt"]
    mask = batch["target_mask"].bool()  # [B, N]
    b_idx, n_idx = torch.nonzero(mask, as_tuple=True)
    current = gt["target_current"][b_idx, n_idx].to(torch.float64)  # [R, 7]
    future = gt["target_future"][b_idx, n_idx].to(torch.float64)  # [R, 80, 5]
    states = torch.cat([current[:, None, :5], future], dim=1)
    valid = torch.cat([gt["target_current_valid"][b_idx, n_idx, None], gt["target_future_valid"][b_idx, n_idx]], 1)
    row = gt["target_row"][b_idx, n_idx].to(torch.int64)
    box_future = gt["box_future"].to(torch.float64)  # [B, A', 16, 5]
    box_valid = gt["box_future_valid"].bool() & gt["box_current_valid"].bool()[..., None]
    size = box_future[b_idx, row.clamp(min=0), :, 2:4]
    ids = batch.get("target_ids")
    return TargetGroundTruth(
        object_type=batch["target_type"][b_idx, n_idx].to(torch.int64),
        states=states,
        valid=valid.bool(),
        size=size,
        boxes=box_future,
        box_valid=box_valid,
        scene_index=b_idx.to(torch.int64),
        row=row,
        scenario_ids=list(batch.get("scenario_id", [])),
        object_id=ids[b_idx, n_idx].to(torch.int64) if ids is not None else None,
    )


def from_scene_records(records: Sequence[dict]) -> TargetGroundTruth:
    """GT of the targets of prepared scene records (contracts section 2), in each record's scene frame."""
    max_rows = max([len(r["track_ids"]) for r in records], default=0)
    boxes = torch.zeros(len(records), max_rows, C.NUM_PREDICTION_POINTS, 5, dtype=torch.float64)
    box_valid = torch.zeros(len(records), max_rows, C.NUM_PREDICTION_POINTS, dtype=torch.bool)
    parts: dict[str, list] = {k: [] for k in ("type", "states", "valid", "size", "scene", "row", "id")}
    for i, rec in enumerate(records):
        rows = len(rec["track_ids"])
        boxes[i, :rows] = torch.as_tensor(np.array(rec["box_future"], dtype=np.float64))
        current_valid = torch.as_tensor(np.array(rec["history_valid"])[:, -1])
        box_valid[i, :rows] = torch.as_tensor(np.array(rec["box_future_valid"])) & current_valid[:, None]
        target = torch.as_tensor(np.array(rec["target_index"], dtype=np.int64))
        history = torch.as_tensor(np.array(rec["history"], dtype=np.float64))[target, -1]  # [N, 9]
        current = history[:, [0, 1, 6, 7, 8]]
        future = torch.as_tensor(np.array(rec["future"], dtype=np.float64))
        parts["states"].append(torch.cat([current[:, None], future], dim=1))
        parts["valid"].append(torch.cat([current_valid[target, None], torch.as_tensor(np.array(rec["future_valid"]))], 1))
        parts["size"].append(boxes[i, target, :, 2:4])
        parts["type"].append(torch.as_tensor(np.array(rec["object_types"], dtype=np.int64))[target])
        parts["scene"].append(torch.full((len(target),), i, dtype=torch.int64))
        parts["row"].append(target)
        parts["id"].append(torch.as_tensor(np.array(rec["track_ids"], dtype=np.int64))[target])
    def cat(name: str, shape: tuple, dtype: torch.dtype) -> torch.Tensor:
        return torch.cat(parts[name]) if parts[name] else torch.zeros(shape, dtype=dtype)
    return TargetGroundTruth(
        object_type=cat("type", (0,), torch.int64),
        states=cat("states", (0, 81, 5), torch.float64),
        valid=cat("valid", (0, 81), torch.bool).bool(),
        size=cat("size", (0, 16, 2), torch.float64),
        boxes=boxes,
        box_valid=box_valid,
        scene_index=cat("scene", (0,), torch.int64),
        row=cat("row", (0,), torch.int64),
        scenario_ids=[str(r["scenario_id"]) for r in records],
        object_id=cat("id", (0,), torch.int64),
    )
