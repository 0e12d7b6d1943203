"""Prep's byte-level Scenario decoder (data_prep.wire_scenario) and the map segmentation, against
independent references: the proto message's attributes, and a point-by-point Python implementation
of the segmenting rule; the prep path's scenes and shards are those of the full parse, byte for byte.
Every test runs with prep's C decoders and with its numpy ones (data_prep.native)."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from google.protobuf.message import DecodeError

from data_prep import native
from data_prep import scenario_features as sf
from data_prep.prep import run_prep
from data_prep.proto import map_pb2, scenario_pb2
from data_prep.shards import ShardWriter, quantize_xy
from data_prep.synth.generate import generate_scenario_bytes
from data_prep.tfrecord import iter_records, write_records
from data_prep.wire_scenario import WireScenario, decode_scenario, decode_scenarios
from data_prep.womd import CROSSWALK, DRIVEWAY, ROAD_EDGE_BASE, ROAD_LINE_BASE, SPEED_BUMP, STOP_SIGN

# ---------------------------------------------------------------- references (message attributes)


def _attribute_tracks(s: scenario_pb2.Scenario) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ids = np.array([t.id for t in s.tracks], dtype=np.int64)
    types = np.array([t.object_type for t in s.tracks], dtype=np.int64)
    states = np.array([[(st.center_x, st.center_y, st.center_z, st.length, st.width, st.height, st.heading,
                         st.velocity_x, st.velocity_y, float(st.valid)) for st in t.states] for t in s.tracks])
    return ids, types, states


def _attribute_map(s: scenario_pb2.Scenario) -> tuple[list, np.ndarray, np.ndarray, np.ndarray]:
    """Per feature: points [(x, y, z)], type code (-1: no geometry), id, is-polyline."""
    points, types, ids, poly = [], [], [], []
    polygon_code = {"crosswalk": CROSSWALK, "speed_bump": SPEED_BUMP, "driveway": DRIVEWAY}
    for f in s.map_features:
        kind = f.WhichOneof("feature_data")
        ids.append(f.id)
        poly.append(kind in ("lane", "road_line", "road_edge"))
        if kind == "lane":
            types.append(f.lane.type)
            points.append([(p.x, p.y, p.z) for p in f.lane.polyline])
        elif kind in ("road_line", "road_edge"):
            sub = getattr(f, kind)
            types.append((ROAD_LINE_BASE if kind == "road_line" else ROAD_EDGE_BASE) + sub.type)
            points.append([(p.x, p.y, p.z) for p in sub.polyline])
        elif kind in polygon_code:
            types.append(polygon_code[kind])
            points.append([(p.x, p.y, p.z) for p in getattr(f, kind).polygon])
        elif kind == "stop_sign":
            types.append(STOP_SIGN)
            q = f.stop_sign.position
            points.append([(q.x, q.y, q.z)])
        else:
            types.append(-1)
            points.append([])
    return points, np.array(types, dtype=np.int64), np.array(ids, dtype=np.int64), np.array(poly, dtype=bool)


def _reference_segments(points: list, types: np.ndarray, is_polyline: np.ndarray, spacing: float = 1.0,
                        gap: float = 5.0, P: int = sf.POINTS_PER_SEGMENT) -> tuple[list, list]:
    """The module docstring's rule, point by point: segments as lists of (x, y, z), and their feature rows.

    Arc lengths are differences of one running sum over all points in order (the rule's definition),
    each step np.hypot of the coordinate differences."""
    flat = []  # (feature, x, y, z, is_polyline)
    for f, (pts, t, poly) in enumerate(zip(points, types.tolist(), is_polyline.tolist(), strict=True)):
        if not pts or t < 0:
            continue
        closed = list(pts) + ([pts[0]] if not poly and len(pts) > 2 else [])
        flat += [(f, *p, poly) for p in closed]
    pieces, total, base = [], 0.0, 0.0
    for i, (f, x, y, z, poly) in enumerate(flat):
        step = 0.0 if i == 0 else float(np.hypot(x - flat[i - 1][1], y - flat[i - 1][2]))
        new_piece = i == 0 or f != flat[i - 1][0] or (poly and step > gap)
        step = 0.0 if new_piece else step
        total += step
        if new_piece:
            pieces.append([])
            base = total
        pieces[-1].append((f, (x, y, z), poly, total - base))
    segments, feats = [], []
    for piece in pieces:
        kept = [p for k, p in enumerate(piece)
                if not p[2] or k in (0, len(piece) - 1) or math.floor(p[3] / spacing) != math.floor(piece[k - 1][3] / spacing)]
        i = 0
        while True:
            segments.append([p[1] for p in kept[i : i + P]])
            feats.append(kept[0][0])
            if i + P >= len(kept):
                break
            i += P - 1
    return segments, feats


def _grid(segments: list, P: int = sf.POINTS_PER_SEGMENT) -> tuple[np.ndarray, np.ndarray]:
    out = np.zeros((len(segments), P, 3))
    valid = np.zeros((len(segments), P), dtype=bool)
    for m, seg in enumerate(segments):
        out[m, : len(seg)] = seg
        valid[m, : len(seg)] = True
    return out, valid


def _assert_same_scene(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        if isinstance(a[k], np.ndarray):
            assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, k
            assert a[k].tobytes() == b[k].tobytes(), k
        else:
            assert a[k] == b[k], k


# ---------------------------------------------------------------- scenarios


def _edge_scenario() -> scenario_pb2.Scenario:
    """Every layout the decoder takes: short invalid states, negative ids, tracks without an id or a type,
    each map feature kind, optional fields set to zero, lane tails of every field, stop-sign lanes,
    no-geometry features."""
    s = scenario_pb2.Scenario(scenario_id="edges", current_time_index=10, sdc_track_index=1)
    s.timestamps_seconds.extend(np.arange(91) * 0.1)
    rng = np.random.default_rng(3)
    for tid, otype in ((-5, 0), (200_000, 1), (3, 4)):
        t = s.tracks.add(id=tid, object_type=otype)
        for k in range(91):
            if tid == 3 and k % 5 == 0:
                t.states.add(center_z=-0.25, valid=False)  # WOMD's short record of an invalid step
            else:
                x, y = rng.normal(size=2) * 30
                t.states.add(center_x=x, center_y=y, center_z=0.5, length=4.5, width=2.0, height=1.5,
                             heading=float(rng.uniform(-3, 3)), velocity_x=1.0, velocity_y=-0.5, valid=True)
    # tracks whose id or type is left out (protobuf's default: 0): their headers are walked field by field
    for header in ({"object_type": 2}, {"id": 7}):
        t = s.tracks.add(**header)
        for k in range(91):
            t.states.add(center_x=float(k), center_y=2.0, center_z=0.0, length=1.0, width=1.0, height=1.0,
                         heading=0.0, velocity_x=1.0, velocity_y=0.0, valid=k > 3)
    s.tracks_to_predict.add(track_index=1, difficulty=1)
    s.tracks_to_predict.add(track_index=2)
    s.objects_of_interest.append(200_000)
    lane = s.map_features.add(id=11).lane
    lane.speed_limit_mph, lane.type, lane.interpolating = 25.0, 2, True
    for k in range(45):
        lane.polyline.add(x=0.37 * k, y=0.1 * k, z=0.1)
    lane.entry_lanes.extend([12, -3])
    lane.exit_lanes.append(99)
    lane.left_neighbors.add(feature_id=12, self_start_index=1, self_end_index=30).boundaries.add(boundary_feature_id=5)
    lane.right_neighbors.add(feature_id=13)
    lane.left_boundaries.add(lane_start_index=0, lane_end_index=10, boundary_feature_id=20, boundary_type=1)
    lane.right_boundaries.add(boundary_feature_id=21)
    zero_lane = s.map_features.add(id=12).lane
    zero_lane.type = 0  # set to the default: written, read as 0
    for k in range(3):
        zero_lane.polyline.add(x=5.0, y=float(k), z=0.0)
    s.map_features.add(id=13).lane.entry_lanes.append(1)  # a lane without points
    line = s.map_features.add(id=-20).road_line
    line.type = 6
    for k in list(range(8)) + list(range(30, 60)):  # a 11 m gap: two pieces
        line.polyline.add(x=0.4 * k, y=-3.0, z=0.0)
    edge = s.map_features.add(id=21).road_edge  # no type: 0
    for k in range(25):
        edge.polyline.add(x=-0.6 * k, y=4.0 + 0.01 * k, z=1.0)
    for kind, corners in (("crosswalk", 4), ("speed_bump", 3), ("driveway", 2)):
        poly = getattr(s.map_features.add(id=30 + corners), kind)
        for c in range(corners):
            poly.polygon.add(x=float(c), y=float(c * c), z=0.3)
    sign = s.map_features.add(id=40).stop_sign
    sign.lane.extend([11, 12])
    sign.position.x, sign.position.y, sign.position.z = 2.0, -1.0, 0.0
    s.map_features.add(id=41).stop_sign.position.CopyFrom(map_pb2.MapPoint(x=0.0, y=0.0, z=0.5))  # no lanes
    s.map_features.add(id=42)  # no geometry at all
    s.dynamic_map_states.extend([scenario_pb2.DynamicMapState() for _ in range(91)])
    s.dynamic_map_states[10].lane_states.add(lane=11, state=4)
    s.dynamic_map_states[10].lane_states.add(lane=12, state=6)
    return s


def _varint(v: int) -> bytes:
    v &= (1 << 64) - 1
    out = bytearray()
    while True:
        out.append((v & 0x7F) | (0x80 if v > 0x7F else 0))
        v >>= 7
        if not v:
            return bytes(out)


def _field(num: int, payload: bytes) -> bytes:
    return _varint(num << 3 | 2) + _varint(len(payload)) + payload


def _with_feature(raw: bytes, feature_payload: bytes) -> bytes:
    """`raw` with one more map feature (a repeated field: appending is adding)."""
    return raw + _field(8, feature_payload)


def _point(x: float, y: float, z: float) -> bytes:
    return map_pb2.MapPoint(x=x, y=y, z=z).SerializeToString()


@pytest.fixture(autouse=True, params=native.CHOICES)
def prep_kernels(request, monkeypatch) -> str:
    """Each test once with the C decoders (`FLOWS_PREP_KERNELS=native`) and once with the numpy ones."""
    monkeypatch.setenv(native.SWITCH, request.param)
    if request.param == "native" and native.library() is None:
        pytest.skip(f"no C decoders here: {native.unavailable_reason()}")
    return request.param


@pytest.fixture(scope="module")
def real_payload(womd_sample_file) -> bytes:
    return next(iter_records(womd_sample_file)).data


def _payloads(real_payload: bytes) -> list[bytes]:
    return [real_payload, _edge_scenario().SerializeToString(), *generate_scenario_bytes(3, 1)]


# ---------------------------------------------------------------- tests


def test_decoded_arrays_are_the_message_attributes(real_payload):
    for raw in _payloads(real_payload):
        s = scenario_pb2.Scenario.FromString(raw)
        d = decode_scenario(raw)
        assert d is not None, s.scenario_id
        ids, types, states = _attribute_tracks(s)
        np.testing.assert_array_equal(d.track_ids, ids)
        np.testing.assert_array_equal(d.object_types, types)
        assert d.states.shape == states.shape and d.states.tobytes() == np.ascontiguousarray(states).tobytes()
        points, mtypes, mids, poly = _attribute_map(s)
        np.testing.assert_array_equal(d.map_counts, [len(p) for p in points])
        ref = np.array([q for p in points for q in p], dtype=np.float64).reshape(-1, 3)
        assert d.map_xyz.shape == ref.shape and np.ascontiguousarray(d.map_xyz).tobytes() == ref.tobytes()
        np.testing.assert_array_equal(d.map_types, mtypes)
        np.testing.assert_array_equal(d.map_ids, mids)
        np.testing.assert_array_equal(d.map_is_polyline, poly)
        light = scenario_pb2.Scenario()
        light.CopyFrom(s)
        del light.tracks[:], light.map_features[:]
        assert d.light == light


def test_segment_map_follows_the_rule_point_by_point(real_payload):
    for raw in _payloads(real_payload):
        s = scenario_pb2.Scenario.FromString(raw)
        points, types, ids, poly = _attribute_map(s)
        segments, feats = _reference_segments(points, types, poly)
        ref_pts, ref_valid = _grid(segments)
        for spacing, gap in ((1.0, 5.0), (0.7, 2.0)):
            if (spacing, gap) != (1.0, 5.0):
                segments, feats = _reference_segments(points, types, poly, spacing, gap)
                ref_pts, ref_valid = _grid(segments)
            got, valid, feat = sf.segment_map([np.array(p).reshape(-1, 3) for p in points], types, ids, poly,
                                              spacing, gap)
            np.testing.assert_array_equal(feat, feats)
            np.testing.assert_array_equal(valid, ref_valid)
            assert got.tobytes() == ref_pts.tobytes()


def test_scene_map_points_are_the_reference_segments_in_the_scene_frame(real_payload):
    s = scenario_pb2.Scenario.FromString(real_payload)
    scene = sf.scene_from_bytes(real_payload, "val")
    points, types, ids, poly = _attribute_map(s)
    segments, feats = _reference_segments(points, types, poly)
    assert len(segments) <= 1024  # no segment selection here: every segment is kept
    pts, valid = _grid(segments)
    sdc = s.tracks[s.sdc_track_index].states[s.current_time_index]
    c, sn = np.cos(sdc.heading), np.sin(sdc.heading)
    dx, dy = pts[..., 0] - sdc.center_x, pts[..., 1] - sdc.center_y
    xy = np.stack([c * dx + sn * dy, c * dy - sn * dx], axis=-1)
    xy[~valid] = 0.0
    np.testing.assert_array_equal(scene["map_points_xy_um"], quantize_xy(xy, "reference"))
    np.testing.assert_array_equal(scene["map_point_valid"], valid)
    np.testing.assert_array_equal(scene["map_feature_ids"], ids[feats])
    np.testing.assert_array_equal(scene["map_types"], types[feats])
    np.testing.assert_array_equal(scene["map_points"][..., 2], np.where(valid, pts[..., 2], 0.0).astype(np.float32))


@pytest.mark.parametrize("split,max_segments", [("val", 1024), ("test", 1024), ("val", 100)])
def test_prep_path_scene_is_the_full_parse_scene(real_payload, split, max_segments):
    for raw in _payloads(real_payload):
        full = sf.extract_scene(scenario_pb2.Scenario.FromString(raw), split, max_map_segments=max_segments)
        _assert_same_scene(sf.scene_from_bytes(raw, split, max_map_segments=max_segments), full)


def _merged_lane(raw: bytes) -> bytes:
    """A lane whose polyline continues after its boundaries (two LaneCenters merged: legal, not canonical)."""
    a = map_pb2.LaneCenter(type=1)
    a.polyline.add(x=1.0, y=2.0, z=0.0)
    a.polyline.add(x=1.5, y=2.0, z=0.0)
    a.left_boundaries.add(boundary_feature_id=3)
    b = map_pb2.LaneCenter()
    b.polyline.add(x=2.0, y=2.0, z=0.0)
    return _with_feature(raw, _varint(1 << 3) + _varint(77) + _field(3, a.SerializeToString() + b.SerializeToString()))


def _layouts_left_to_protobuf(raw: bytes) -> dict[str, bytes]:
    road_line_point_without_z = map_pb2.MapPoint(x=1.0, y=2.0).SerializeToString()
    return {
        "merged lane": _merged_lane(raw),
        "unknown top-level field (two-byte tag)": raw + _varint(100 << 3) + _varint(1),
        "point without z": _with_feature(raw, b"\x08\x05" + _field(4, _field(2, road_line_point_without_z))),
        "lane type outside its enum": _with_feature(raw, b"\x08\x06" + _field(3, b"\x10\x07" + _field(8, _point(0, 0, 0)))),
        "two features in one record": _with_feature(raw, b"\x08\x07" + _field(5, _field(2, _point(1, 1, 1)))
                                                    + b"\x08\x09" + _field(5, _field(2, _point(2, 2, 2)))),
        "stop sign without position": _with_feature(raw, b"\x08\x08" + _field(7, b"\x08\x01")),
        "stop sign position without x, y": _with_feature(raw, b"\x08\x0a" + _field(7, _field(2, map_pb2.MapPoint(
            z=1.0).SerializeToString()))),
    }


def test_other_layouts_take_the_full_parse_with_the_same_scene(real_payload):
    # the real scene's ~200 lanes take the vectorised steps of the lane checks, the small one the Python walk
    for raw in (_edge_scenario().SerializeToString(), real_payload):
        for name, variant in _layouts_left_to_protobuf(raw).items():
            assert decode_scenario(variant) is None, name
            # (features added far from the real scene's SDC: both paths refuse it the same way)
            try:
                full = sf.extract_scene(scenario_pb2.Scenario.FromString(variant), "val")
            except sf.SceneError as exc:
                with pytest.raises(sf.SceneError, match=re.escape(str(exc))):
                    sf.scene_from_bytes(variant, "val")
                continue
            _assert_same_scene(sf.scene_from_bytes(variant, "val"), full)


def test_truncated_or_foreign_bytes_never_decode():
    raw = _edge_scenario().SerializeToString()
    for cut in (1, 7, len(raw) // 3, len(raw) - 5):
        assert decode_scenario(raw[:cut]) is None
        with pytest.raises(DecodeError):
            sf.scene_from_bytes(raw[:cut], "val")
    assert decode_scenario(b"\xff" * 64) is None
    # a map feature whose id varint is cut by the feature's end (once read as an id-only feature)
    for truncated in (_with_feature(raw, b"\x08"), _with_feature(raw, b"\x08\x96")):
        with pytest.raises(DecodeError):
            scenario_pb2.Scenario.FromString(truncated)
        assert decode_scenario(truncated) is None


def _short_scenario() -> bytes:
    """A test-split scenario of 11 steps (another step count than the others: decoded in its own group)."""
    s = scenario_pb2.Scenario(scenario_id="short", current_time_index=10, sdc_track_index=0)
    s.timestamps_seconds.extend(np.arange(11) * 0.1)
    t = s.tracks.add(id=4, object_type=1)
    for k in range(11):
        t.states.add(center_x=float(k), center_y=1.0, center_z=0.0, length=4.0, width=2.0, height=1.5,
                     heading=0.1, velocity_x=10.0, velocity_y=0.0, valid=True)
    s.tracks_to_predict.add(track_index=0)
    s.map_features.add(id=3).road_edge.polyline.add(x=1.0, y=2.0, z=0.0)
    return s.SerializeToString()


def _assert_same_decoded(a: WireScenario | None, b: WireScenario | None, name: str) -> None:
    assert (a is None) == (b is None), name
    if a is None:
        return
    assert a.light == b.light, name
    for field in ("track_ids", "object_types", "states", "map_xyz", "map_counts", "map_types", "map_ids",
                  "map_is_polyline"):
        x, y = getattr(a, field), getattr(b, field)
        assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), (name, field)


def test_scenes_decoded_together_are_each_decoded_alone(real_payload):
    edge = _edge_scenario().SerializeToString()
    variants = _layouts_left_to_protobuf(edge)
    pool = {"real": real_payload, "edge": edge, "short": _short_scenario(), "truncated": edge[: len(edge) // 3],
            "foreign": b"\xff" * 64, **{f"synthetic {k}": b for k, b in enumerate(generate_scenario_bytes(3, 1))},
            **variants}
    batches = [
        ["real", "edge", "synthetic 0", "real", "synthetic 1", "synthetic 2"],  # one joined decode
        ["short", "real", "short", "edge"],  # two step counts: two groups
        ["edge", "merged lane", "real", "truncated", "point without z", "foreign"],  # a layout for protobuf: one by one
        list(variants),  # none decodes
        ["real"], [],
    ]
    for names in batches:
        got = decode_scenarios([pool[n] for n in names])
        assert len(got) == len(names)
        for name, d in zip(names, got, strict=True):
            _assert_same_decoded(d, decode_scenario(pool[name]), name)
    # the joined arrays are split at each scene's own tracks, features and points
    got = decode_scenarios([real_payload, edge])
    assert len(got[1].track_ids) == len(_edge_scenario().tracks) and got[1].map_xyz.shape[0] == got[1].map_counts.sum()


def test_prep_decodes_records_in_batches_with_the_per_record_result(real_payload, tmp_path):
    """A file of more records than one decode batch, some of them left to protobuf or bad: the shard holds
    each good record's `extract_scene` of its full parse, in record order, and the bad ones are skipped."""
    from data_prep import prep

    renamed = []
    for k in range(prep.DECODE_BATCH + 3):
        s = scenario_pb2.Scenario.FromString(real_payload)
        s.scenario_id = f"real-{k}"
        renamed.append(s.SerializeToString())
    bad = b"\x0a\x05ab"  # a scenario_id cut short: not a Scenario
    other = _edge_scenario()
    other.scenario_id = "edges-merged-lane"
    records = [*renamed[:3], _merged_lane(other.SerializeToString()), bad, *renamed[3:], _edge_scenario().SerializeToString()]
    assert decode_scenario(records[3]) is None  # left to protobuf
    write_records(tmp_path / "in.tfrecord", records)
    summary = run_prep(str(tmp_path / "in.tfrecord"), tmp_path / "prep", "val", progress=False, on_error="skip")
    assert [e["record"] for e in summary["manifest"]["skipped"]] == [4]
    (shard,) = sorted((tmp_path / "prep").glob("shard-*"))
    writer = ShardWriter(tmp_path / shard.name)
    for raw in records:
        if raw is not bad:
            writer.add(sf.extract_scene(scenario_pb2.Scenario.FromString(raw), "val"))
    writer.close()
    assert shard.read_bytes() == (tmp_path / shard.name).read_bytes()


def test_prep_shard_is_the_full_parse_shard_byte_for_byte(womd_sample_file, real_payload, tmp_path):
    run_prep(str(womd_sample_file), tmp_path / "prep", "val", progress=False)
    (shard,) = sorted((tmp_path / "prep").glob("shard-*"))
    scene = sf.extract_scene(scenario_pb2.Scenario.FromString(real_payload), "val")
    writer = ShardWriter(tmp_path / shard.name)
    writer.add(scene)
    writer.close()
    assert shard.read_bytes() == (tmp_path / shard.name).read_bytes()
