"""scene_to_sample: local frames against a direct per-token computation, selection, invariance."""

from __future__ import annotations

import math

import numpy as np
import pytest
from data_scene_factory import (
    assert_agent_features_close,
    assert_map_features_close,
    assert_target_future_close,
    random_scene,
    rigid_transform_scene,
)

from flows.data.features import AGENT_FEATURE_DIM, MAP_FEATURE_DIM, scene_to_sample


def _rot(theta: float) -> np.ndarray:
    """Matrix taking scene-frame vectors into a frame of heading theta."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, s], [-s, c]])


def test_agent_features_match_direct_computation() -> None:
    scene = random_scene(num_agents=12, num_targets=3, seed=1)
    sample = scene_to_sample(scene, max_agents=64, max_map=64)
    assert sample["agent_features"].shape == (12, 11, AGENT_FEATURE_DIM)
    hist, valid = scene["history"].astype(np.float64), scene["history_valid"]
    sdc = int(np.flatnonzero(scene["is_sdc"])[0])
    z_ref = hist[sdc, 10, 2]
    targets = set(scene["target_index"].tolist())
    for a in range(12):
        last = max(t for t in range(11) if valid[a, t])
        px, py, ph = hist[a, last, 0], hist[a, last, 1], hist[a, last, 6]
        np.testing.assert_allclose(sample["agent_pose"][a], [px, py, ph], atol=1e-6)
        R = _rot(ph)
        for t in range(11):
            f = sample["agent_features"][a, t]
            if not valid[a, t]:
                assert not f.any()
                continue
            xy = R @ (hist[a, t, :2] - [px, py])
            v = R @ hist[a, t, 7:9]
            if t > 0 and valid[a, t - 1]:
                acc = (v - R @ hist[a, t - 1, 7:9]) / 0.1
            else:
                acc = np.zeros(2)
            one_hot = [float(scene["object_types"][a] == k) for k in (1, 2, 3, 4)]
            want = [
                *xy, hist[a, t, 2] - z_ref,
                math.cos(hist[a, t, 6] - ph), math.sin(hist[a, t, 6] - ph),
                *v, *acc, *hist[a, t, 3:6], *one_hot,
                float(scene["is_sdc"][a]), float(a in targets), float(scene["is_interest"][a]),
                (t - 10) / 10, 1.0,
            ]
            np.testing.assert_allclose(f, want, atol=2e-4, rtol=1e-5)


def test_map_features_match_direct_computation() -> None:
    scene = random_scene(num_map=25, seed=2)
    sample = scene_to_sample(scene, max_agents=64, max_map=64)
    assert sample["map_features"].shape == (25, 20, MAP_FEATURE_DIM)
    pts, valid = scene["map_points"].astype(np.float64), scene["map_point_valid"]
    sdc = int(np.flatnonzero(scene["is_sdc"])[0])
    z_ref = scene["history"][sdc, 10, 2]
    tl_slot = {0: 0, 1: 1, 2: 2, 3: 3, 4: 1, 5: 2, 6: 3, 7: 1, 8: 2}
    for m in range(25):
        idx = [p for p in range(20) if valid[m, p]]
        origin = pts[m, idx[0], :2]
        far = max(idx, key=lambda p: np.linalg.norm(pts[m, p, :2] - origin))
        chord = pts[m, far, :2] - origin
        heading = math.atan2(chord[1], chord[0]) if np.linalg.norm(chord) > 1e-6 else 0.0
        np.testing.assert_allclose(sample["map_pose"][m], [*origin, heading], atol=1e-5)
        R = _rot(heading)
        for p in range(20):
            f = sample["map_features"][m, p]
            if not valid[m, p]:
                assert not f.any()
                continue
            local = R @ (pts[m, p, :2] - origin)
            nxt = R @ ((pts[m, p + 1, :2] - pts[m, p, :2]) / np.linalg.norm(pts[m, p + 1, :2] - pts[m, p, :2])) if (
                p + 1 < 20 and valid[m, p + 1]
            ) else np.zeros(2)
            prev = R @ (pts[m, p - 1, :2] - origin) if p > 0 and valid[m, p - 1] else local
            tl = np.zeros(4)
            tl[tl_slot[int(scene["map_tl_state"][m])]] = 1
            want = [*local, pts[m, p, 2] - z_ref, *nxt, *prev, *tl]
            np.testing.assert_allclose(f, want, atol=1e-4)
    np.testing.assert_array_equal(sample["map_type"], scene["map_types"].astype(np.int64))


def test_target_future_in_target_frame_and_gt_in_scene_frame() -> None:
    scene = random_scene(seed=3)
    sample = scene_to_sample(scene, max_agents=64, max_map=64)
    tgt = scene["target_index"]
    for n, a in enumerate(tgt):
        ph = scene["history"][a, 10, 6]
        R = _rot(float(ph))
        for t in range(80):
            if scene["future_valid"][n, t]:
                want = R @ (scene["future"][n, t, :2].astype(np.float64) - scene["history"][a, 10, :2])
                np.testing.assert_allclose(sample["target_future"][n, t], want, atol=1e-4)
            else:
                assert not sample["target_future"][n, t].any()
    # a target moving forward has positive x in its own frame
    np.testing.assert_array_equal(sample["target_ids"], scene["track_ids"][tgt])
    np.testing.assert_array_equal(sample["target_type"], scene["object_types"][tgt].astype(np.int64))
    gt = sample["gt"]
    np.testing.assert_array_equal(gt["target_future"], scene["future"])
    np.testing.assert_array_equal(gt["target_current"], scene["history"][tgt, 10][:, [0, 1, 6, 7, 8, 3, 4]])
    np.testing.assert_array_equal(gt["box_future"], scene["box_future"])
    np.testing.assert_array_equal(gt["target_row"], tgt)
    np.testing.assert_array_equal(gt["box_current_valid"], scene["history_valid"][:, 10])


def test_selection_keeps_targets_and_nearest() -> None:
    scene = random_scene(num_agents=40, num_targets=4, num_map=80, seed=4)
    sample = scene_to_sample(scene, max_agents=10, max_map=16)
    assert sample["agent_pose"].shape[0] == 10 and sample["map_pose"].shape[0] == 16
    # targets kept, and target_index points at their new rows
    rows_pose = sample["agent_pose"][sample["target_index"]]
    full = scene_to_sample(scene, max_agents=1000, max_map=1000)
    np.testing.assert_allclose(rows_pose, full["agent_pose"][scene["target_index"]])
    np.testing.assert_array_equal(sample["target_ids"], scene["track_ids"][scene["target_index"]])
    np.testing.assert_array_equal(sample["agent_features"][sample["target_index"], 10, 17], 1.0)
    # the kept non-targets are the nearest ones to any target
    tpos = full["agent_pose"][scene["target_index"], :2]
    dist = np.linalg.norm(full["agent_pose"][:, None, :2] - tpos[None], axis=-1).min(1)
    dist[scene["target_index"]] = -1
    kept_poses = {tuple(p) for p in sample["agent_pose"].tolist()}
    nearest = np.argsort(dist)[:10]
    assert {tuple(p) for p in full["agent_pose"][nearest].tolist()} == kept_poses
    # gt stays the full record
    assert sample["gt"]["box_future"].shape[0] == 40
    # map: the kept segments are those with the nearest centres
    pts, pv = scene["map_points"], scene["map_point_valid"]
    centre = (pts[..., :2] * pv[..., None]).sum(1) / pv.sum(1)[:, None]
    mdist = np.linalg.norm(centre[:, None] - tpos[None], axis=-1).min(1)
    want = np.sort(np.argsort(mdist)[:16])
    np.testing.assert_allclose(sample["map_pose"], full["map_pose"][want], atol=1e-6)


def test_agent_invalid_now_takes_last_valid_pose() -> None:
    scene = random_scene(seed=5)
    gone = [a for a in range(len(scene["history"])) if not scene["history_valid"][a, 10]]
    assert gone
    sample = scene_to_sample(scene, max_agents=64, max_map=64)
    for a in gone:
        last = max(t for t in range(11) if scene["history_valid"][a, t])
        np.testing.assert_allclose(sample["agent_pose"][a], scene["history"][a, last, [0, 1, 6]])
        assert sample["agent_features"][a, last, 0] == pytest.approx(0.0, abs=1e-5)


@pytest.mark.parametrize("angle,shift", [(0.7, (13.0, -4.0)), (-2.9, (-25.0, 8.0))])
def test_local_features_invariant_to_rigid_motion_of_scene(angle: float, shift: tuple[float, float]) -> None:
    scene = random_scene(num_agents=30, num_map=60, seed=6)
    moved = rigid_transform_scene(scene, angle, shift)
    a = scene_to_sample(scene, max_agents=12, max_map=25)
    b = scene_to_sample(moved, max_agents=12, max_map=25)
    assert_target_future_close(a, b)
    assert_map_features_close(a, b)
    assert_agent_features_close(a, b)
    for key in ("agent_valid", "map_point_valid", "agent_type", "map_type", "target_index"):
        np.testing.assert_array_equal(a[key], b[key])
    # poses move with the scene
    c, s = math.cos(angle), math.sin(angle)
    xy = a["agent_pose"][:, :2].astype(np.float64) @ np.array([[c, s], [-s, c]]) + shift
    np.testing.assert_allclose(b["agent_pose"][:, :2], xy, atol=1e-3)


def test_bad_target_index_is_reported() -> None:
    scene = random_scene(seed=7)
    scene["target_index"] = np.array([0, 99], dtype=np.int64)
    with pytest.raises(ValueError, match="target_index"):
        scene_to_sample(scene, 8, 8)
