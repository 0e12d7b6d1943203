"""Random scene records (docs/contracts.md section 2), helpers to shard them, invariance tolerances."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from data_prep.shards import SCHEMA_VERSION, ShardWriter, write_manifest
from flows.data.features import AGENT_FEATURE_DIM, MAP_FEATURE_DIM


def random_scene(
    num_agents: int = 15,
    num_targets: int = 3,
    num_map: int = 30,
    num_points: int = 20,
    seed: int = 0,
    scenario_id: str | None = None,
) -> dict:
    """A scene record with random but plausible content (some agents invalid now, partial segments)."""
    rng = np.random.default_rng(seed)
    A, N, M, P = num_agents, num_targets, num_map, num_points
    start = rng.normal(0, 30, (A, 2))
    heading = rng.uniform(-math.pi, math.pi, A)
    speed = rng.uniform(0, 12, A)
    yaw_rate = rng.normal(0, 0.1, A)
    t = np.arange(91) * 0.1
    h = heading[:, None] + yaw_rate[:, None] * t
    vx, vy = speed[:, None] * np.cos(h), speed[:, None] * np.sin(h)
    x = start[:, :1] + np.cumsum(vx, 1) * 0.1
    y = start[:, 1:] + np.cumsum(vy, 1) * 0.1
    z = rng.normal(0, 1, (A, 1)) + 0.01 * t
    size = rng.uniform(0.5, 5, (A, 3))
    state = np.stack(
        [x, y, np.broadcast_to(z, x.shape), *(np.broadcast_to(size[:, i : i + 1], x.shape) for i in range(3)), h, vx, vy],
        -1,
    ).astype(np.float32)  # [A, 91, 9]
    valid = rng.random((A, 91)) > 0.15
    targets = rng.choice(A, N, replace=False)
    valid[targets, 10] = True
    sdc = int(rng.choice(np.setdiff1d(np.arange(A), targets)))
    valid[sdc, 10] = True
    # a few non-target agents invalid at the current step but valid earlier
    others = np.setdiff1d(np.arange(A), np.append(targets, sdc))
    gone = others[:2]
    valid[gone, 8:11] = False
    valid[gone, 3] = True
    history = state[:, :11] * valid[:, :11, None]
    future = state[targets, 11:][..., [0, 1, 6, 7, 8]] * valid[targets, 11:, None]
    box_steps = np.arange(15, 91, 5)
    box = state[:, box_steps][..., [0, 1, 3, 4, 6]] * valid[:, box_steps, None]

    seg_start = rng.normal(0, 40, (M, 2))
    seg_dir = rng.uniform(-math.pi, math.pi, M)
    bend = rng.normal(0, 0.05, M)
    s = np.arange(P) * 0.5
    ang = seg_dir[:, None] + bend[:, None] * s
    px = seg_start[:, :1] + np.cumsum(0.5 * np.cos(ang), 1)
    py = seg_start[:, 1:] + np.cumsum(0.5 * np.sin(ang), 1)
    pz = rng.normal(0, 1, (M, 1)) + 0.0 * px
    counts = rng.integers(1, P + 1, M)
    counts[0] = P
    point_valid = np.arange(P)[None, :] < counts[:, None]
    points = np.stack([px, py, pz], -1).astype(np.float32) * point_valid[..., None]
    return {
        "scenario_id": scenario_id or f"scene{seed}",
        "origin": np.array([1234.5 + seed, -987.25, 0.3], dtype=np.float64),
        "track_ids": rng.permutation(np.arange(100, 100 + A)).astype(np.int64),
        "object_types": rng.integers(1, 5, A).astype(np.int8),
        "is_sdc": np.arange(A) == sdc,
        "is_interest": rng.random(A) > 0.8,
        "history": history.astype(np.float32),
        "history_valid": valid[:, :11].copy(),
        "target_index": targets.astype(np.int64),
        "target_difficulty": rng.integers(1, 3, N).astype(np.int8),
        "future": future.astype(np.float32),
        "future_valid": valid[targets, 11:].copy(),
        "box_future": box.astype(np.float32),
        "box_future_valid": valid[:, box_steps].copy(),
        "map_points": points,
        "map_point_valid": point_valid,
        "map_types": rng.integers(0, 21, M).astype(np.int8),
        "map_feature_ids": np.arange(M, dtype=np.int64) * 3,
        "map_tl_state": rng.integers(0, 9, M).astype(np.int8),
    }


def rigid_transform_scene(scene: dict, angle: float, shift: tuple[float, float]) -> dict:
    """Rotate the scene frame by `angle` and translate it by `shift` (every position, heading, velocity)."""
    c, s = math.cos(angle), math.sin(angle)

    def xy(arr: np.ndarray, xi: int, yi: int) -> np.ndarray:
        out = arr.astype(np.float64)
        x, y = out[..., xi].copy(), out[..., yi].copy()
        out[..., xi] = c * x - s * y + shift[0]
        out[..., yi] = s * x + c * y + shift[1]
        return out

    def vel(arr: np.ndarray, xi: int, yi: int) -> np.ndarray:
        x, y = arr[..., xi].copy(), arr[..., yi].copy()
        arr[..., xi] = c * x - s * y
        arr[..., yi] = s * x + c * y
        return arr

    out = dict(scene)
    hist = xy(scene["history"], 0, 1)
    hist[..., 6] += angle
    hist = vel(hist, 7, 8)
    out["history"] = (hist * scene["history_valid"][..., None]).astype(np.float32)
    fut = xy(scene["future"], 0, 1)
    fut[..., 2] += angle
    fut = vel(fut, 3, 4)
    out["future"] = (fut * scene["future_valid"][..., None]).astype(np.float32)
    box = xy(scene["box_future"], 0, 1)
    box[..., 4] += angle
    out["box_future"] = (box * scene["box_future_valid"][..., None]).astype(np.float32)
    pts = xy(scene["map_points"], 0, 1)
    out["map_points"] = (pts * scene["map_point_valid"][..., None]).astype(np.float32)
    return out


def write_split(directory: Path, scenes: list[dict], split: str = "train", per_shard: int = 4) -> Path:
    """Shard `scenes` with the project's ShardWriter and write a manifest (zero normalisation stats)."""
    directory.mkdir(parents=True, exist_ok=True)
    shards = []
    for k in range(0, len(scenes), per_shard):
        name = f"{split}-{k // per_shard:05d}.shard"
        writer = ShardWriter(directory / name)
        for scene in scenes[k : k + per_shard]:
            writer.add(scene)
        digest, size = writer.close()
        shards.append({"name": name, "num_scenes": len(scenes[k : k + per_shard]), "sha256": digest, "bytes": size})
    zeros = [[[0.0, 0.0]] * 80] * 3
    manifest = {
        "schema_version": SCHEMA_VERSION,
        "split": split,
        "num_scenes": len(scenes),
        "num_targets": int(sum(len(s["target_index"]) for s in scenes)),
        "num_skipped_records": 0,
        "skipped": [],
        "shards": shards,
        "normalization": {
            "types": ["VEHICLE", "PEDESTRIAN", "CYCLIST"],
            "mean": zeros,
            "std": [[[1.0, 1.0]] * 80] * 3,
            "count": [0, 0, 0],
        },
        "created_by": "tests/data_scene_factory.py",
    }
    write_manifest(directory, manifest)
    return directory


# ------------------------------------------------ invariance tolerances (float32 records)
EPS32 = float(np.finfo(np.float32).eps)


def _assert_within(a: np.ndarray, b: np.ndarray, tol: np.ndarray, what: str) -> None:
    """|a - b| <= tol (tol broadcast over the trailing axes), with the worst offender in the message."""
    tol = tol.reshape(tol.shape + (1,) * (a.ndim - tol.ndim))
    excess = np.abs(a.astype(np.float64) - b) - tol
    worst = np.unravel_index(np.argmax(excess), excess.shape)
    assert excess.max() <= 0, f"{what}: |diff| exceeds tolerance by {excess.max():.3g} at {worst}"


def assert_map_features_close(a: dict, b: dict) -> None:
    """Samples' map features equal to 1e-5, or to 4 float32 ulps of the segment's distance from the
    scene origin when larger (records hold scene-frame points as float32); unit directions to that
    rounding over the segment's shortest step."""
    feats, valid = a["map_features"], a["map_point_valid"]
    reach = np.abs(a["map_pose"][:, :2]).max(-1) + np.abs(feats[..., :2]).max(axis=(1, 2))  # [M]
    step = np.linalg.norm(feats[:, 1:, :2] - feats[:, :-1, :2], axis=-1)
    min_step = np.where(valid[:, 1:] & valid[:, :-1], step, np.inf).min(axis=1)
    min_step = np.where(np.isfinite(min_step), np.maximum(min_step, 1e-3), 1.0)
    tol = np.maximum(1e-5, 4 * EPS32 * reach)  # rounding of the points and of the heading's baseline
    keep = [i for i in range(MAP_FEATURE_DIM) if i not in (3, 4)]
    _assert_within(feats[..., keep], b["map_features"][..., keep], tol, "map features")
    dir_tol = np.maximum(1e-5, 4 * EPS32 * reach / min_step)
    _assert_within(feats[..., 3:5], b["map_features"][..., 3:5], dir_tol, "map directions")


def assert_target_future_close(a: dict, b: dict) -> None:
    """Target-frame futures equal to 1e-5, plus the float32 rounding of the target's heading (WOMD
    stores headings as float32) times the distance travelled, plus 4 ulps of the scene-frame reach."""
    fut = a["target_future"].astype(np.float64)  # [N, 80, 2]
    reach = np.abs(a["agent_pose"][a["target_index"], :2]).max(-1)[:, None] + np.abs(fut).max(-1)
    tol = 1e-5 + 2 * EPS32 * math.pi * np.linalg.norm(fut, axis=-1) + 4 * EPS32 * reach  # [N, 80]
    _assert_within(a["target_future"], b["target_future"], tol, "target futures")


def assert_agent_features_close(a: dict, b: dict) -> None:
    """Samples' agent features equal to 1e-5 (or 2 float32 ulps of the agent's distance when larger),
    except ax/ay: a 0.1 s difference of float32 velocities carries their rounding x10."""
    feats = a["agent_features"]
    reach = np.abs(a["agent_pose"][:, :2]).max(-1) + np.abs(feats[..., :2]).max(axis=(1, 2))  # [A]
    speed = np.abs(feats[..., 5:7]).max(axis=(1, 2))
    keep = [i for i in range(AGENT_FEATURE_DIM) if i not in (7, 8)]
    _assert_within(feats[..., keep], b["agent_features"][..., keep], np.maximum(1e-5, 2 * EPS32 * reach), "agents")
    acc_tol = np.maximum(1e-5, 4 * EPS32 * np.maximum(speed, 1.0) / 0.1)
    _assert_within(feats[..., 7:9], b["agent_features"][..., 7:9], acc_tol, "agent accelerations")
