"""Scene record -> model sample: tokens with scene-frame poses and local-frame features."""

from __future__ import annotations

from typing import Any

import numpy as np

from data_prep.womd import CURRENT_INDEX, HISTORY_STEPS

# Layouts are documented in docs/contracts.md section 9; the model reads these dims.
AGENT_FEATURE_DIM = 21
MAP_FEATURE_DIM = 11

NUM_HISTORY = HISTORY_STEPS
DT = 0.1
# Columns of the scene record's `history` rows (contracts section 2).
_X, _Y, _Z, _LEN, _WID, _HGT, _HEAD, _VX, _VY = range(9)
# Traffic-light State -> one-hot slot: 0 none/unknown, 1 stop, 2 caution, 3 go (arrow and flashing folded in).
_TL_SLOT = np.array([0, 1, 2, 3, 1, 2, 3, 1, 2], dtype=np.int64)
_EPS = 1e-6


def _rotate(x: np.ndarray, y: np.ndarray, cos: np.ndarray, sin: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotate (x, y) by -theta given cos/sin of theta (scene frame -> token frame)."""
    return cos * x + sin * y, -sin * x + cos * y


def agent_poses(history: np.ndarray, history_valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pose (x, y, heading) at the current step, or at the last valid history step; and whether any step is valid."""
    # history [A, 11, 9], history_valid [A, 11] -> pose [A, 3], has_valid [A]
    num = history.shape[0]
    last = (NUM_HISTORY - 1) - np.argmax(history_valid[:, ::-1], axis=1)
    has_valid = history_valid.any(axis=1)
    rows = history[np.arange(num), last]
    pose = np.stack([rows[:, _X], rows[:, _Y], rows[:, _HEAD]], axis=-1).astype(np.float32)
    pose[~has_valid] = 0.0
    return pose, has_valid


def select_agents(pose: np.ndarray, target_index: np.ndarray, max_agents: int) -> np.ndarray:
    """Rows (ascending) of the up to max(max_agents, N) agents nearest to any target; targets always kept."""
    num = pose.shape[0]
    keep = max(max_agents, len(target_index))
    if num <= keep:
        return np.arange(num)
    diff = pose[:, None, :2] - pose[None, target_index, :2]  # [A, N, 2]
    dist = np.sqrt((diff**2).sum(-1)).min(axis=1)
    dist[target_index] = -1.0
    rows = np.argpartition(dist, keep - 1)[:keep]
    rows.sort()
    return rows


def agent_features(
    history: np.ndarray,
    history_valid: np.ndarray,
    pose: np.ndarray,
    object_types: np.ndarray,
    is_sdc: np.ndarray,
    is_target: np.ndarray,
    is_interest: np.ndarray,
    z_ref: float,
) -> np.ndarray:
    """Per-step agent features in each agent's own frame, layout of contracts section 9 (zeros at invalid steps)."""
    # history [A, 11, 9], pose [A, 3] -> [A, 11, AGENT_FEATURE_DIM]
    num = history.shape[0]
    cos = np.cos(pose[:, 2:3])
    sin = np.sin(pose[:, 2:3])
    x, y = _rotate(history[..., _X] - pose[:, 0:1], history[..., _Y] - pose[:, 1:2], cos, sin)
    dtheta = history[..., _HEAD] - pose[:, 2:3]
    vx, vy = _rotate(history[..., _VX], history[..., _VY], cos, sin)
    pair = history_valid[:, 1:] & history_valid[:, :-1]
    ax = np.zeros_like(vx)
    ay = np.zeros_like(vy)
    ax[:, 1:] = np.where(pair, (vx[:, 1:] - vx[:, :-1]) / DT, 0.0)
    ay[:, 1:] = np.where(pair, (vy[:, 1:] - vy[:, :-1]) / DT, 0.0)
    out = np.empty((num, NUM_HISTORY, AGENT_FEATURE_DIM), dtype=np.float32)
    out[..., 0] = x
    out[..., 1] = y
    out[..., 2] = history[..., _Z] - z_ref
    out[..., 3] = np.cos(dtheta)
    out[..., 4] = np.sin(dtheta)
    out[..., 5] = vx
    out[..., 6] = vy
    out[..., 7] = ax
    out[..., 8] = ay
    out[..., 9:12] = history[..., _LEN : _HGT + 1]
    types = object_types.astype(np.int64)
    one_hot = (types[:, None] == np.arange(1, 5)[None, :]).astype(np.float32)  # VEHICLE..OTHER; UNSET -> zeros
    out[..., 12:16] = one_hot[:, None, :]
    out[..., 16] = is_sdc[:, None]
    out[..., 17] = is_target[:, None]
    out[..., 18] = is_interest[:, None]
    out[..., 19] = (np.arange(NUM_HISTORY, dtype=np.float32) - CURRENT_INDEX) / 10.0
    out[..., 20] = 1.0
    out *= history_valid[..., None]
    return out


def segment_poses(points: np.ndarray, point_valid: np.ndarray) -> np.ndarray:
    """Pose of each map segment: first valid point, heading towards the valid point farthest from it.

    For a polyline that does not fold back this is the chord, i.e. the mean of its step vectors;
    for a closed polygon (crosswalk, speed bump) a diagonal. The longest baseline keeps the heading
    well conditioned against float32 rounding; a single-point segment (stop sign) gets heading 0.
    """
    # points [M, P, 3], point_valid [M, P] -> [M, 3]
    num = points.shape[0]
    rows = np.arange(num)
    first = np.argmax(point_valid, axis=1)
    origin = points[rows, first, :2]
    ox = points[..., 0] - origin[:, 0:1]
    oy = points[..., 1] - origin[:, 1:2]
    dist2 = ox * ox + oy * oy
    dist2[~point_valid] = -1.0
    far = np.argmax(dist2, axis=1)
    fx, fy = ox[rows, far], oy[rows, far]
    pose = np.empty((num, 3), dtype=np.float32)
    pose[:, :2] = origin
    pose[:, 2] = np.where(fx * fx + fy * fy > _EPS**2, np.arctan2(fy, fx), 0.0)
    pose[~point_valid[rows, first]] = 0.0  # no valid point at all
    return pose


def select_map(points: np.ndarray, point_valid: np.ndarray, target_xy: np.ndarray, max_map: int) -> np.ndarray:
    """Rows (ascending) of the up to max_map segments whose centre (mean valid point) is nearest to any target."""
    # points [M, P, 3], target_xy [N, 2] -> rows [<= max_map]
    count = point_valid.sum(axis=1)
    has = count > 0
    num = points.shape[0]
    if num <= max_map and has.all():
        return np.arange(num)
    centre = (points[..., :2] * point_valid[..., None]).sum(axis=1) / np.maximum(count, 1)[:, None]
    if len(target_xy):
        diff = centre[:, None, :] - target_xy[None, :, :]
        dist = np.sqrt((diff**2).sum(-1)).min(axis=1)
    else:
        dist = np.sqrt((centre**2).sum(-1))
    dist = np.where(has, dist, np.inf)
    keep = min(max_map, int(has.sum()))
    if keep == 0:
        return np.zeros(0, dtype=np.int64)
    rows = np.argpartition(dist, keep - 1)[:keep] if keep < num else np.arange(num)
    rows = rows[np.isfinite(dist[rows])]
    rows.sort()
    return rows


def map_features(points: np.ndarray, point_valid: np.ndarray, pose: np.ndarray, tl_state: np.ndarray, z_ref: float) -> np.ndarray:
    """Per-point map features in each segment's own frame, layout of contracts section 9 (zeros at invalid points)."""
    # points [M, P, 3], pose [M, 3], tl_state [M] -> [M, P, MAP_FEATURE_DIM]
    num, num_points = points.shape[:2]
    valid = point_valid.astype(np.float32)
    cos = np.cos(pose[:, 2:3])
    sin = np.sin(pose[:, 2:3])
    # Channels first: every write below is contiguous; one transposing copy at the end.
    buf = np.empty((MAP_FEATURE_DIM, num, num_points), dtype=np.float32)
    rx = points[..., 0] - pose[:, 0:1]
    ry = points[..., 1] - pose[:, 1:2]
    x, y = buf[0], buf[1]
    np.multiply(cos, rx, out=x)
    x += sin * ry
    x *= valid
    np.multiply(cos, ry, out=y)
    y -= sin * rx
    y *= valid
    np.subtract(points[..., 2], np.float32(z_ref), out=buf[2])
    buf[2] *= valid
    # Unit vector to the next point, from local differences (a rotation keeps lengths).
    sx = x[:, 1:] - x[:, :-1]
    sy = y[:, 1:] - y[:, :-1]
    pair = point_valid[:, 1:] & point_valid[:, :-1]
    norm2 = sx * sx + sy * sy
    ok = pair & (norm2 > _EPS**2)
    inv = np.zeros_like(norm2)
    np.divide(1.0, np.sqrt(norm2, where=ok, out=np.ones_like(norm2)), out=inv, where=ok)
    np.multiply(sx, inv, out=buf[3, :, :-1])
    np.multiply(sy, inv, out=buf[4, :, :-1])
    buf[3:5, :, -1] = 0.0  # the last point has no next point
    # Previous point; the point itself where there is none (its own offset is then zero).
    buf[5] = x
    buf[6] = y
    np.copyto(buf[5, :, 1:], x[:, :-1], where=pair)
    np.copyto(buf[6, :, 1:], y[:, :-1], where=pair)
    slot = _TL_SLOT[np.clip(tl_state.astype(np.int64), 0, len(_TL_SLOT) - 1)]
    one_hot = (slot[None, :] == np.arange(4)[:, None]).astype(np.float32)  # [4, M]
    np.multiply(one_hot[:, :, None], valid[None], out=buf[7:11])
    return np.ascontiguousarray(buf.transpose(1, 2, 0))


def to_target_frame(xy: np.ndarray, valid: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Scene-frame positions [N, T, 2] -> each target's own frame (x forward, y left), zeros where invalid."""
    cos = np.cos(pose[:, 2:3])
    sin = np.sin(pose[:, 2:3])
    x, y = _rotate(xy[..., 0] - pose[:, 0:1], xy[..., 1] - pose[:, 1:2], cos, sin)
    return (np.stack([x, y], axis=-1) * valid[..., None]).astype(np.float32)


def _sdc_height(scene: dict[str, Any]) -> float:
    """Height reference for z features: the SDC's z at the current step (0 when it is not valid there)."""
    rows = np.flatnonzero(scene["is_sdc"])
    if len(rows) and scene["history_valid"][rows[0], CURRENT_INDEX]:
        return float(scene["history"][rows[0], CURRENT_INDEX, _Z])
    return 0.0


def scene_to_sample(scene: dict[str, Any], max_agents: int, max_map: int) -> dict[str, Any]:
    """One scene record (contracts section 2) -> un-batched sample arrays of contracts section 4.

    Arrays may be read-only views of the record (memory map); `collate_scenes` copies them.
    """
    history = np.asarray(scene["history"], dtype=np.float32)  # [A, 11, 9]
    history_valid = np.asarray(scene["history_valid"], dtype=bool)  # [A, 11]
    target_index = np.asarray(scene["target_index"], dtype=np.int64)  # [N]
    num_agents = history.shape[0]
    if history.ndim != 3 or history.shape[1:] != (NUM_HISTORY, 9):
        raise ValueError(f"scene {scene.get('scenario_id')!r}: history has shape {history.shape}, expected [A, 11, 9]")
    if len(target_index) and (target_index.min() < 0 or target_index.max() >= num_agents):
        raise ValueError(
            f"scene {scene.get('scenario_id')!r}: target_index {target_index.tolist()} outside the {num_agents} agents"
        )
    z_ref = _sdc_height(scene)

    pose_all, _ = agent_poses(history, history_valid)
    rows = select_agents(pose_all, target_index, max_agents)
    new_target = np.searchsorted(rows, target_index)
    is_target = np.zeros(len(rows), dtype=bool)
    is_target[new_target] = True
    pose = pose_all[rows]
    agent_valid = history_valid[rows]
    feats = agent_features(
        history[rows],
        agent_valid,
        pose,
        np.asarray(scene["object_types"])[rows],
        np.asarray(scene["is_sdc"])[rows],
        is_target,
        np.asarray(scene["is_interest"])[rows],
        z_ref,
    )

    points = np.asarray(scene["map_points"], dtype=np.float32)  # [M, P, 3]
    point_valid = np.asarray(scene["map_point_valid"], dtype=bool)
    target_pose = pose_all[target_index]
    map_rows = select_map(points, point_valid, target_pose[:, :2], max_map)
    if len(map_rows) != len(points):
        points = points[map_rows]
        point_valid = point_valid[map_rows]
    map_pose = segment_poses(points, point_valid)
    map_feats = map_features(points, point_valid, map_pose, np.asarray(scene["map_tl_state"])[map_rows], z_ref)

    future = np.asarray(scene["future"], dtype=np.float32)  # [N, 80, 5]
    future_valid = np.asarray(scene["future_valid"], dtype=bool)
    current = history[target_index, CURRENT_INDEX]
    object_types = np.asarray(scene["object_types"]).astype(np.int64)
    track_ids = np.asarray(scene["track_ids"]).astype(np.int64)
    return {
        "agent_pose": pose,  # [A, 3]
        "agent_features": feats,  # [A, 11, F_A]
        "agent_valid": agent_valid,
        "agent_type": object_types[rows],
        "map_pose": map_pose,  # [M, 3]
        "map_features": map_feats,  # [M, P, F_M]
        "map_point_valid": point_valid,
        "map_type": np.asarray(scene["map_types"])[map_rows].astype(np.int64),
        "target_index": new_target.astype(np.int64),  # [N]
        "target_type": object_types[target_index],
        "target_future": to_target_frame(future[..., :2], future_valid, target_pose),  # [N, 80, 2]
        "target_future_valid": future_valid,
        "origin": np.asarray(scene["origin"], dtype=np.float64),  # [3]
        "target_ids": track_ids[target_index],
        "scenario_id": str(scene["scenario_id"]),
        "gt": {
            "target_future": future,  # [N, 80, 5] scene frame
            "target_future_valid": future_valid,
            "target_current": current[:, [_X, _Y, _HEAD, _VX, _VY, _LEN, _WID]],  # [N, 7]
            "target_current_valid": history_valid[target_index, CURRENT_INDEX],
            "box_future": np.asarray(scene["box_future"], dtype=np.float32),  # [A', 16, 5]
            "box_future_valid": np.asarray(scene["box_future_valid"], dtype=bool),
            "box_current_valid": history_valid[:, CURRENT_INDEX],  # [A']
            "target_row": target_index,  # [N] rows of A'
        },
    }
