"""Scene extraction: wire-decoder fallbacks agree with the proto attributes, segmenting rules, frames."""

from __future__ import annotations

import numpy as np
import pytest

from data_prep import scenario_features as sf
from data_prep.proto import scenario_pb2
from data_prep.tfrecord import iter_records


def _tiny_scenario() -> scenario_pb2.Scenario:
    s = scenario_pb2.Scenario(scenario_id="tiny", current_time_index=10, sdc_track_index=0)
    s.timestamps_seconds.extend(np.arange(91) * 0.1)
    for tid in range(3):
        t = s.tracks.add(id=100 + tid, object_type=1 + tid)
        for k in range(91):
            if tid == 2 and k % 7 == 0:
                t.states.add(valid=False)  # only `valid` set: a short record
            elif tid == 1 and k > 50:
                t.states.add(center_x=float(k), valid=True)  # most fields absent
            else:
                t.states.add(center_x=10.0 * tid + k, center_y=-3.0 + 0.5 * k, center_z=1.5, length=4.0,
                             width=2.0, height=1.6, heading=0.1 * tid, velocity_x=5.0, velocity_y=0.5,
                             valid=True)
    s.tracks_to_predict.add(track_index=1, difficulty=2)
    s.tracks_to_predict.add(track_index=2)
    lane = s.map_features.add(id=7).lane
    lane.type = 2
    for k in range(30):
        lane.polyline.add(x=0.5 * k, y=1.0, z=0.2)
    lane.polyline.add(x=40.0, y=1.0)  # no z: the whole feature group leaves the fast path
    edge = s.map_features.add(id=8).road_edge
    edge.type = 1
    for k in range(10):
        edge.polyline.add(x=0.5 * k, y=-5.0, z=0.0)
    for k in range(10):  # a 20 m gap, then more points: two pieces
        edge.polyline.add(x=25.0 + 0.5 * k, y=-5.0, z=0.0)
    cw = s.map_features.add(id=9).crosswalk
    for x, y in ((0, 0), (2, 0), (2, 3), (0, 3)):
        cw.polygon.add(x=x, y=y, z=0.0)
    s.map_features.add(id=10).stop_sign.position.x = 3.0
    s.dynamic_map_states.extend([scenario_pb2.DynamicMapState() for _ in range(91)])
    s.dynamic_map_states[10].lane_states.add(lane=7, state=6)
    return s


def test_state_decoder_general_path_matches_attributes():
    s = _tiny_scenario()
    np.testing.assert_array_equal(sf.track_states(s.tracks, 91), sf._states_slow(s.tracks))


def test_map_decoder_fallback_matches_attributes():
    s = _tiny_scenario()
    points, types, ids, is_poly = sf.map_polylines(s.map_features)
    np.testing.assert_array_equal(points[0], [(p.x, p.y, p.z) for p in s.map_features[0].lane.polyline])
    np.testing.assert_array_equal(points[1], [(p.x, p.y, p.z) for p in s.map_features[1].road_edge.polyline])
    np.testing.assert_array_equal(points[3], [[3.0, 0.0, 0.0]])
    assert types.tolist() == [2, 15, 18, 17] and ids.tolist() == [7, 8, 9, 10]
    assert is_poly.tolist() == [True, True, False, False]


def test_segmenting_rules():
    s = _tiny_scenario()
    scene = sf.extract_scene(s, "val")
    fid, valid, pts = scene["map_feature_ids"], scene["map_point_valid"], scene["map_points"]
    # the sdc is at (10, 2) with heading 0 at step 10: the scene frame is a translation here
    x0, y0, h0 = scene["origin"]
    assert (x0, y0, h0) == (10.0, 2.0, 0.0)
    lane = np.nonzero(fid == 7)[0]
    lane_pts = np.concatenate([pts[j][valid[j]] for j in lane])[:, 0] + x0
    # 0.5 m raw points thinned to 1 m with the piece's last point kept; the point at 40 m lies
    # beyond a 5 m gap and starts a new piece: [0, 1, ..., 14, 14.5] and [40]
    np.testing.assert_allclose(lane_pts, [*np.arange(0, 15.0), 14.5, 40.0])
    edge = np.nonzero(fid == 8)[0]
    assert len(edge) == 2  # split at the 20 m gap
    cw = np.nonzero(fid == 9)[0]
    assert len(cw) == 1 and valid[cw[0]].sum() == 5  # closed polygon
    np.testing.assert_array_equal(pts[cw[0], 0], pts[cw[0], 4])
    stop = np.nonzero(fid == 10)[0]
    assert valid[stop].sum() == 1 and scene["map_types"][stop[0]] == 17
    assert scene["map_tl_state"][lane].tolist() == [6] * len(lane)
    assert (scene["map_tl_state"][fid != 7] == 0).all()
    assert not pts[~valid].any()  # padding is zeros


def test_traffic_light_state_is_the_lane_ids_last_listed_state():
    s = _tiny_scenario()
    now = s.dynamic_map_states[10].lane_states
    now.add(lane=8, state=3)  # a road edge: never a lane's light
    now.add(lane=7, state=4)  # lane 7 again: its last state counts
    now.add(lane=123456789, state=2)  # no such feature
    s.dynamic_map_states[9].lane_states.add(lane=7, state=1)  # another step
    scene = sf.extract_scene(s, "val")
    fid, tl = scene["map_feature_ids"], scene["map_tl_state"]
    expect = {7: 4}  # by definition: a dict of the current step's lane states, last one wins, lanes only
    np.testing.assert_array_equal(tl, [expect.get(int(i), 0) for i in fid])
    assert tl.dtype == np.int8


def test_long_polyline_segments_share_end_points():
    pts = [np.stack([np.arange(0, 100.5, 0.5), np.zeros(201), np.zeros(201)], 1)]
    seg, valid, feat = sf.segment_map(pts, np.array([2]), np.array([1]), np.array([True]))
    # 101 kept points (1 m) in segments of 20 sharing ends: ceil(100 / 19) = 6 segments
    assert seg.shape == (6, 20, 3) and feat.tolist() == [0] * 6
    for k in range(5):
        assert valid[k].all()
        np.testing.assert_array_equal(seg[k, -1], seg[k + 1, 0])
    xs = np.concatenate([seg[k][valid[k]][:-1, 0] for k in range(5)] + [seg[5][valid[5]][:, 0]])
    np.testing.assert_allclose(xs, np.arange(0, 101.0))


def test_target_and_validity_handling():
    s = _tiny_scenario()
    scene = sf.extract_scene(s, "val")
    assert scene["track_ids"].tolist() == [100, 101, 102]
    assert scene["target_index"].tolist() == [1, 2]
    assert scene["target_difficulty"].tolist() == [2, 0]
    hv = scene["history_valid"]
    assert hv[2].tolist() == [k % 7 != 0 for k in range(11)]
    assert not scene["history"][2][~hv[2]].any()  # invalid steps are zeros, not filled
    fv = scene["future_valid"][1]
    assert fv.tolist() == [k % 7 != 0 for k in range(11, 91)]
    assert not scene["future"][1][~fv].any()
    with pytest.raises(sf.SceneError, match="sdc_track_index"):
        bad = scenario_pb2.Scenario()
        bad.CopyFrom(s)
        bad.sdc_track_index = 2
        bad.tracks[2].states[10].valid = False
        sf.extract_scene(bad, "val")


def _rigid(s: scenario_pb2.Scenario, angle: float, shift: tuple[float, float]) -> scenario_pb2.Scenario:
    c, si = np.cos(angle), np.sin(angle)
    out = scenario_pb2.Scenario()
    out.CopyFrom(s)

    def move(p):
        x, y = p.x, p.y
        p.x, p.y = c * x - si * y + shift[0], si * x + c * y + shift[1]

    for t in out.tracks:
        for st in t.states:
            if not st.valid:
                continue
            x, y = st.center_x, st.center_y
            st.center_x, st.center_y = c * x - si * y + shift[0], si * x + c * y + shift[1]
            vx, vy = st.velocity_x, st.velocity_y
            st.velocity_x, st.velocity_y = c * vx - si * vy, si * vx + c * vy
            st.heading = st.heading + angle
    for m in out.map_features:
        kind = m.WhichOneof("feature_data")
        sub = getattr(m, kind)
        if kind == "stop_sign":
            move(sub.position)
        else:
            for p in (sub.polyline if kind in ("lane", "road_line", "road_edge") else sub.polygon):
                move(p)
    return out


def test_scene_frame_is_invariant_to_rigid_motion(womd_sample_file):
    s = scenario_pb2.Scenario.FromString(next(iter_records(womd_sample_file)).data)
    a = sf.extract_scene(s, "val")
    b = sf.extract_scene(_rigid(s, 0.7, (1234.5, -321.0)), "val")
    for key in ("track_ids", "history_valid", "future_valid", "map_point_valid", "map_types", "map_feature_ids"):
        np.testing.assert_array_equal(a[key], b[key])
    def split_heading(x, col):
        ang = x[..., col].astype(np.float64)
        rest = np.delete(x, col, axis=-1)
        return rest, ang

    for key, col in (("history", 6), ("future", 2)):
        ra, ha = split_heading(a[key], col)
        rb, hb = split_heading(b[key], col)
        np.testing.assert_allclose(ra, rb, atol=1e-4)
        np.testing.assert_allclose(np.angle(np.exp(1j * (ha - hb))), 0.0, atol=1e-5)
    np.testing.assert_allclose(a["map_points"], b["map_points"], atol=1e-4)


def test_map_segment_budget_keeps_the_nearest(womd_sample_file):
    s = scenario_pb2.Scenario.FromString(next(iter_records(womd_sample_file)).data)
    full = sf.extract_scene(s, "val")
    cut = sf.extract_scene(s, "val", max_map_segments=50)
    assert len(cut["map_types"]) == 50 < len(full["map_types"])
    rows = full["target_index"]
    anchors = full["history"][rows, 10, :2]  # all three targets are valid now

    def dist(scene):
        d = np.linalg.norm(scene["map_points"][:, :, None, :2] - anchors[None, None], axis=-1).min(-1)
        return np.where(scene["map_point_valid"], d, np.inf).min(-1)

    d_full, d_cut = dist(full), dist(cut)
    assert d_cut.max() <= np.sort(d_full)[49] + 1e-4  # exactly the 50 nearest
    # kept in their original order, unchanged
    key = [(int(f), tuple(p[0])) for f, p in zip(full["map_feature_ids"], full["map_points"], strict=True)]
    pos = [key.index((int(f), tuple(p[0]))) for f, p in zip(cut["map_feature_ids"], cut["map_points"], strict=True)]
    assert pos == sorted(pos)


def test_cli_help_explains_prep_and_dump(capsys):
    from flows.cli import main

    with pytest.raises(SystemExit):
        main(["prep", "--help"])
    text = capsys.readouterr().out
    assert "--input" in text and "--split" in text and "flows prep dump --data DIR --scenario-id ID" in text


def test_decoding_from_raw_bytes_gives_the_same_scene(womd_sample_file):
    raw = next(iter_records(womd_sample_file)).data
    s = scenario_pb2.Scenario.FromString(raw)
    tiny = _tiny_scenario()
    for scenario, data in ((s, raw), (tiny, tiny.SerializeToString())):
        a = sf.extract_scene(scenario, "val")
        b = sf.extract_scene(scenario, "val", raw=data)
        assert a.keys() == b.keys()
        for key in a:
            if key != "scenario_id":
                np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    # bytes that do not belong to the scenario are ignored (the object path is used)
    c = sf.extract_scene(tiny, "val", raw=raw)
    np.testing.assert_array_equal(c["history"], sf.extract_scene(tiny, "val")["history"])
