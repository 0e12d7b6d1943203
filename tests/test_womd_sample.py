"""Every fact of ../shared/womd_sample/README.md, asserted from our own reader, decoder and extractor."""

from __future__ import annotations

import collections

import numpy as np
import pytest

from data_prep import scenario_features as sf
from data_prep.scenarios import iter_scenarios
from data_prep.tfrecord import iter_records

TTP = [  # track_index, object_id, type, difficulty, valid future steps, valid at 2 Hz 5/9/15, speed
    (72, 2320, 2, 1, 80, (True, True, True), 1.587),
    (43, 1676, 1, 1, 69, (True, True, False), 14.690),
    (42, 1675, 1, 2, 80, (True, True, True), 5.090),
]
KIND_POINTS = {"lane": 10_135, "road_line": 4_182, "road_edge": 5_279}


@pytest.fixture(scope="module")
def scenario(womd_sample_file):
    items = list(iter_scenarios(womd_sample_file, split="val"))
    assert len(items) == 1
    return items[0][1]


@pytest.fixture(scope="module")
def scene(scenario):
    return sf.extract_scene(scenario, "val")


def test_file_framing(womd_sample_file):
    records = list(iter_records(womd_sample_file, verify=True))  # both CRCs verified
    assert len(records) == 1
    assert womd_sample_file.stat().st_size == 952_963
    assert len(records[0].data) == 952_947 == womd_sample_file.stat().st_size - 16


def test_ids_tracks_types_and_steps(scenario):
    assert scenario.scenario_id == "637f20cafde22ff8"
    assert len(scenario.tracks) == 83
    types = collections.Counter(t.object_type for t in scenario.tracks)
    assert types == {1: 70, 2: 10, 3: 3}
    assert all(len(t.states) == 91 for t in scenario.tracks)
    assert sum(t.states[10].valid for t in scenario.tracks) == 50
    ts = np.array(scenario.timestamps_seconds)
    assert len(ts) == 91 and ts[0] == 0.0 and ts[-1] == pytest.approx(9.00004, abs=5e-6)
    assert scenario.current_time_index == 10
    assert scenario.sdc_track_index == 82
    ids = [t.id for t in scenario.tracks]
    assert ids[82] == 2406 == max(ids)
    assert list(scenario.objects_of_interest) == []
    assert len(scenario.dynamic_map_states) == 91
    assert sum(len(d.lane_states) for d in scenario.dynamic_map_states) == 1_092


def test_fast_state_decoder_matches_attributes(scenario):
    states = sf.track_states(scenario.tracks, 91)  # numpy wire decoder
    ref = np.array([[(s.center_x, s.center_y, s.center_z, s.length, s.width, s.height, s.heading,
                      s.velocity_x, s.velocity_y, s.valid) for s in t.states] for t in scenario.tracks])
    np.testing.assert_array_equal(states, ref)
    assert int(states[:, 10, 9].sum()) == 50


def test_tracks_to_predict_table(scenario, scene):
    ttp = [(p.track_index, p.difficulty) for p in scenario.tracks_to_predict]
    assert ttp == [(r[0], r[3]) for r in TTP]
    rows = scene["target_index"]
    np.testing.assert_array_equal(scene["track_ids"][rows], [r[1] for r in TTP])
    np.testing.assert_array_equal(scene["object_types"][rows], [r[2] for r in TTP])
    np.testing.assert_array_equal(scene["target_difficulty"], [r[3] for r in TTP])
    np.testing.assert_array_equal(scene["future_valid"].sum(axis=1), [r[4] for r in TTP])
    # 2 Hz step k of the 16-step official form is 10 Hz future element 4 + 5k
    two_hz = scene["future_valid"][:, 4::5]
    assert two_hz.shape == (3, 16)
    for i, r in enumerate(TTP):
        assert tuple(two_hz[i, [5, 9, 15]]) == r[5]
    # the speed is frame independent: |v| in the scene frame == |v| global
    speed = np.hypot(scene["history"][rows, 10, 7], scene["history"][rows, 10, 8])
    np.testing.assert_allclose(speed, [r[6] for r in TTP], atol=5e-4)
    for r in TTP:  # and from the proto directly
        st = scenario.tracks[r[0]].states[10]
        assert np.hypot(st.velocity_x, st.velocity_y) == pytest.approx(r[6], abs=5e-4)


def test_sdc_and_agents(scenario, scene):
    kept_ref = [i for i, t in enumerate(scenario.tracks) if any(s.valid for s in t.states[:11])]
    np.testing.assert_array_equal(scene["track_ids"], [scenario.tracks[i].id for i in kept_ref])
    assert scene["is_sdc"].sum() == 1
    assert scene["track_ids"][scene["is_sdc"]][0] == 2406
    assert not scene["is_interest"].any()  # objects_of_interest is empty
    assert scene["history_valid"][:, 10].sum() == 50  # every track valid now has a valid history step
    sdc = scene["history"][scene["is_sdc"]][0, 10]
    np.testing.assert_allclose(sdc[[0, 1, 6]], 0.0, atol=1e-6)  # the scene frame's origin


def test_map_feature_and_point_counts(scenario):
    kinds = collections.Counter(m.WhichOneof("feature_data") for m in scenario.map_features)
    assert len(scenario.map_features) == 301
    assert kinds == {"lane": 199, "road_line": 59, "road_edge": 28, "stop_sign": 8,
                     "crosswalk": 4, "speed_bump": 3}
    assert kinds.get("driveway", 0) == 0
    points, types, ids, is_poly = sf.map_polylines(scenario.map_features)  # numpy wire decoder
    by_kind = collections.Counter()
    for m, p in zip(scenario.map_features, points, strict=True):
        by_kind[m.WhichOneof("feature_data")] += len(p)
        kind = m.WhichOneof("feature_data")
        sub = getattr(m, kind)
        raw = ([sub.position] if kind == "stop_sign" else
               sub.polyline if kind in KIND_POINTS else sub.polygon)
        np.testing.assert_array_equal(p, np.array([(q.x, q.y, q.z) for q in raw]).reshape(-1, 3))
    for kind, n in KIND_POINTS.items():
        assert by_kind[kind] == n
    assert sum(by_kind[k] for k in KIND_POINTS) == 19_596
    assert by_kind["crosswalk"] == 16 and by_kind["speed_bump"] == 16
    assert by_kind["stop_sign"] == 8
    assert sum(by_kind.values()) == 19_636
    assert is_poly.sum() == 199 + 59 + 28


def test_map_segments_cover_every_feature(scenario, scene):
    # 1,024 segments are allowed and this scene needs fewer, so no feature is dropped
    assert len(scene["map_types"]) <= 1024
    assert set(scene["map_feature_ids"].tolist()) == {m.id for m in scenario.map_features}
    kind_of = {m.id: m.WhichOneof("feature_data") for m in scenario.map_features}
    ranges = {"lane": (0, 3), "road_line": (5, 13), "road_edge": (14, 16), "stop_sign": (17, 17),
              "crosswalk": (18, 18), "speed_bump": (19, 19)}
    for fid, t in zip(scene["map_feature_ids"], scene["map_types"], strict=True):
        lo, hi = ranges[kind_of[int(fid)]]
        assert lo <= t <= hi
    stop_segments = scene["map_types"] == sf.STOP_SIGN
    assert stop_segments.sum() == 8
    assert (scene["map_point_valid"][stop_segments].sum(axis=1) == 1).all()
    # closed polygons: every corner, then the first again
    corners = {m.id: len(getattr(m, m.WhichOneof("feature_data")).polygon) for m in scenario.map_features
               if m.WhichOneof("feature_data") in ("crosswalk", "speed_bump")}
    poly = np.nonzero(np.isin(scene["map_types"], [sf.CROSSWALK, sf.SPEED_BUMP]))[0]
    assert len(poly) == 7 and sum(corners.values()) == 32
    for j in poly:
        n = corners[int(scene["map_feature_ids"][j])]
        assert scene["map_point_valid"][j].sum() == n + 1
        np.testing.assert_array_equal(scene["map_points"][j, 0], scene["map_points"][j, n])


def test_traffic_light_state_at_current_step(scenario, scene):
    states = {ls.lane: ls.state for ls in scenario.dynamic_map_states[10].lane_states}
    lane = scene["map_types"] <= 3
    for fid, t, st in zip(scene["map_feature_ids"], lane, scene["map_tl_state"], strict=True):
        assert st == (states.get(int(fid), 0) if t else 0)
    assert (scene["map_tl_state"] == 4).sum() > 0  # LANE_STATE_STOP lanes exist at step 10
