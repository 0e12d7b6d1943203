"""One prepared scene back in its scenario's GLOBAL frame, as an npz (debugging, independent checks).

Keys of the npz (A agents, N targets, M map segments, P = 20 points; invalid entries are 0):

| key | dtype | shape | meaning |
|---|---|---|---|
| `scenario_id` | str | [] | |
| `origin` | float64 | [3] | x0, y0, h0 of the scene frame (global) |
| `track_ids` | int64 | [A] | `Track.id` |
| `object_types` | int8 | [A] | WOMD codes |
| `is_sdc`, `is_interest` | bool | [A] | |
| `target_track_ids` | int64 | [N] | `Track.id` of each `tracks_to_predict` entry, in order |
| `target_index` | int64 | [N] | rows of the agent arrays |
| `target_difficulty` | int8 | [N] | |
| `history_xy` | float64 | [A, 11, 2] | global x, y |
| `history_z` | float64 | [A, 11] | global z |
| `history_heading` | float64 | [A, 11] | global heading, wrapped to [-pi, pi) |
| `history_velocity` | float64 | [A, 11, 2] | global vx, vy |
| `history_size` | float64 | [A, 11, 3] | length, width, height |
| `history_valid` | bool | [A, 11] | |
| `future_xy` | float64 | [N, 80, 2] | global x, y of the targets (all 0 for the test split) |
| `future_heading` | float64 | [N, 80] | |
| `future_velocity` | float64 | [N, 80, 2] | |
| `future_valid` | bool | [N, 80] | |
| `map_points_xy` | float64 | [M, P, 2] | global x, y |
| `map_points_z` | float64 | [M, P] | |
| `map_point_valid` | bool | [M, P] | |
| `map_types`, `map_tl_state` | int8 | [M] | codes of contracts section 1, traffic-light state |
| `map_feature_ids` | int64 | [M] | `MapFeature.id` |

Scene-frame x, y are stored as int32 micrometres (`data_prep.shards`) and read back exactly
(`SplitReader.get(i, exact=True)`), so a global x, y comes back within 0.5e-6 m per scene-frame
coordinate of the raw proto value (at most 0.71e-6 m in distance). z, headings, velocities and
sizes are stored as float32.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from data_prep import shards as shards_mod


def scene_to_global(scene: dict) -> dict[str, np.ndarray]:
    """The dump arrays of one scene record (see the module docstring); give it float64 positions
    (`ShardReader.get(i, exact=True)`) for the exact global x, y."""
    x0, y0, h0 = (float(v) for v in scene["origin"])
    c, s = np.cos(h0), np.sin(h0)
    rot = np.array([[c, -s], [s, c]])  # R(h0): scene -> global

    def xy(a: np.ndarray, valid: np.ndarray) -> np.ndarray:
        g = np.asarray(a, dtype=np.float64) @ rot.T + np.array([x0, y0])
        g[~valid] = 0.0
        return g

    def vel(a: np.ndarray, valid: np.ndarray) -> np.ndarray:
        g = np.asarray(a, dtype=np.float64) @ rot.T
        g[~valid] = 0.0
        return g

    def heading(a: np.ndarray, valid: np.ndarray) -> np.ndarray:
        g = (np.asarray(a, dtype=np.float64) + h0 + np.pi) % (2 * np.pi) - np.pi
        return np.where(valid, g, 0.0)

    hist = scene["history"]
    hv = np.asarray(scene["history_valid"])
    fut = scene["future"]
    fv = np.asarray(scene["future_valid"])
    mp = scene["map_points"]
    mv = np.asarray(scene["map_point_valid"])
    target_index = np.asarray(scene["target_index"], dtype=np.int64)
    return {
        "scenario_id": np.array(scene["scenario_id"]),
        "origin": np.asarray(scene["origin"], dtype=np.float64),
        "track_ids": np.asarray(scene["track_ids"]),
        "object_types": np.asarray(scene["object_types"]),
        "is_sdc": np.asarray(scene["is_sdc"]),
        "is_interest": np.asarray(scene["is_interest"]),
        "target_track_ids": np.asarray(scene["track_ids"])[target_index],
        "target_index": target_index,
        "target_difficulty": np.asarray(scene["target_difficulty"]),
        "history_xy": xy(hist[..., 0:2], hv),
        "history_z": np.where(hv, np.asarray(hist[..., 2], dtype=np.float64), 0.0),
        "history_heading": heading(hist[..., 6], hv),
        "history_velocity": vel(hist[..., 7:9], hv),
        "history_size": np.where(hv[..., None], np.asarray(hist[..., 3:6], dtype=np.float64), 0.0),
        "history_valid": hv,
        "future_xy": xy(fut[..., 0:2], fv),
        "future_heading": heading(fut[..., 2], fv),
        "future_velocity": vel(fut[..., 3:5], fv),
        "future_valid": fv,
        "map_points_xy": xy(mp[..., 0:2], mv),
        "map_points_z": np.where(mv, np.asarray(mp[..., 2], dtype=np.float64), 0.0),
        "map_point_valid": mv,
        "map_types": np.asarray(scene["map_types"]),
        "map_tl_state": np.asarray(scene["map_tl_state"]),
        "map_feature_ids": np.asarray(scene["map_feature_ids"]),
    }


def read_scene_global(data_dir: str | os.PathLike, scenario_id: str) -> dict[str, np.ndarray]:
    """One scene of a prepared split in the global frame (its shard's sha256 checked; KeyError when absent)."""
    split = shards_mod.open_split(data_dir, verify=False)
    index = split.index_of(scenario_id)
    shard_no, _ = split.locate(index)
    entry = split.manifest["shards"][shard_no]
    actual = shards_mod.sha256_file(split.shards[shard_no].path)
    if actual != entry["sha256"]:
        raise shards_mod.ShardError(
            f"{split.shards[shard_no].path}: sha256 mismatch: manifest expects {entry['sha256']}, file has {actual}"
        )
    return scene_to_global(split.get(index, exact=True))


def dump_scene(data_dir: str | os.PathLike, scenario_id: str, out_npz: str | os.PathLike) -> Path:
    """Write one scene of a prepared split in the global frame to `out_npz` (atomically)."""
    arrays = read_scene_global(data_dir, scenario_id)
    out = Path(out_npz)
    if out.suffix != ".npz":
        out = out.with_name(out.name + ".npz")  # np.savez would append it to the temp name otherwise
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp.npz")
    try:
        np.savez(tmp, **arrays)
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
    return out
