"""Prep's C decoders (data_prep.native) against its numpy ones: the same segmentation indices, states and
points bit for bit, the same refusals of other layouts, the same shards; the switch and the fallback."""

from __future__ import annotations

import numpy as np
import pytest

from data_prep import native, wire, wire_scenario
from data_prep import scenario_features as sf
from data_prep.prep import run_prep
from data_prep.proto import scenario_pb2
from data_prep.synth.generate import generate_scenario_bytes
from data_prep.tfrecord import iter_records, write_records
from flows import c_library


@pytest.fixture(autouse=True)
def needs_library(monkeypatch):
    monkeypatch.setenv(native.SWITCH, "native")
    if native.library() is None:
        pytest.skip(f"no C decoders here: {native.unavailable_reason()}")


def _numpy(monkeypatch, fn, *args):
    """fn(*args) with the numpy decoders."""
    with monkeypatch.context() as m:
        m.setenv(native.SWITCH, "numpy")
        assert native.library() is None
        return fn(*args)


def _same_layout(a: sf._Layout, b: sf._Layout) -> None:
    assert a.num_segments == b.num_segments
    for key in ("rows", "flat", "dup", "dup_flat", "seg_feat"):
        np.testing.assert_array_equal(getattr(a, key), getattr(b, key), err_msg=key)
        assert getattr(a, key).dtype == getattr(b, key).dtype == np.int64, key


def _random_map(rng: np.random.Generator) -> tuple:
    """Features of every kind the rule distinguishes: polylines with gaps and points on exact bin edges,
    polygons of 1 to 5 corners, stop signs, empty and dropped features."""
    lens, types, poly, pts = [], [], [], []
    for _ in range(int(rng.integers(0, 40))):
        kind = rng.choice(["polyline", "grid", "polygon", "stop", "empty", "dropped"])
        if kind == "polyline":
            n = int(rng.integers(1, 120))
            step = rng.uniform(0.05, 2.0, size=(n, 2)) * rng.choice([-1, 1], size=2)
            step[rng.random(n) < 0.05] *= 10.0  # gaps
            xy = np.cumsum(step, axis=0)
        elif kind == "grid":  # steps of exactly 0.5 m or 5 m: arc lengths land on bin edges and on the gap
            n = int(rng.integers(2, 80))
            xy = np.stack([np.cumsum(rng.choice([0.5, 0.25, 5.0], size=n)), np.zeros(n)], axis=1)
        elif kind == "polygon":
            n = int(rng.integers(1, 6))
            xy = rng.normal(size=(n, 2)) * 4
        elif kind == "stop":
            n, xy = 1, rng.normal(size=(1, 2))
        else:
            n = 0 if kind == "empty" else int(rng.integers(1, 10))
            xy = rng.normal(size=(n, 2))
        lens.append(n)
        types.append(-1 if kind == "dropped" else int(rng.integers(0, 20)))
        poly.append(kind in ("polyline", "grid"))
        pts.append(xy + rng.normal(size=2) * 100)
    xy = np.concatenate(pts) if pts else np.zeros((0, 2))
    return (xy[:, 0].copy(), xy[:, 1].copy(), np.array(lens, dtype=np.int64), np.array(types, dtype=np.int64),
            np.array(poly, dtype=bool))


@pytest.mark.parametrize("spacing,gap,P", [(1.0, 5.0, 20), (0.5, 2.0, 3), (1.0, 5.0, 2), (3.0, 10.0, 7)])
def test_segmentation_indices_are_the_numpy_ones(monkeypatch, spacing, gap, P):
    rng = np.random.default_rng(int(P * 10 + gap))
    for _ in range(60):
        args = (*_random_map(rng), spacing, gap, P)
        _same_layout(sf._layout(*args), _numpy(monkeypatch, sf._layout, *args))


def test_segmentation_of_real_and_synthetic_maps(monkeypatch, womd_sample_file):
    raws = [next(iter_records(womd_sample_file)).data, *generate_scenario_bytes(6, 3)]
    for raw in raws:
        d = wire_scenario.decode_scenario(raw)
        args = (d.map_xyz[:, 0], d.map_xyz[:, 1], d.map_counts, d.map_types, d.map_is_polyline, 1.0, 5.0, 20)
        _same_layout(sf._layout(*args), _numpy(monkeypatch, sf._layout, *args))


def test_segmentation_refuses_inconsistent_lengths():
    x = np.zeros(5)
    with pytest.raises(ValueError, match="add up to the 5 points given .they add up to 6"):
        native.map_segments(x, x, np.array([6]), np.array([1]), np.array([True]), 1.0, 5.0, 20)
    with pytest.raises(ValueError, match="smallest -1"):
        native.map_segments(x, x, np.array([6, -1]), np.array([1, 1]), np.array([True, True]), 1.0, 5.0, 20)
    with pytest.raises(ValueError, match=r"points_per_segment >= 2 \(1\)"):
        native.map_segments(x, x, np.array([5]), np.array([1]), np.array([True]), 1.0, 5.0, 1)
    with pytest.raises(ValueError, match="do not match"):
        native.map_segments(x, x[:4], np.array([5]), np.array([1]), np.array([True]), 1.0, 5.0, 20)


def _decoded(raw: bytes) -> tuple | None:
    d = wire_scenario.decode_scenario(raw)
    return None if d is None else (d.track_ids, d.object_types, d.states, d.map_xyz, d.map_counts, d.map_types)


def _track(tid: int, states: list[dict]) -> scenario_pb2.Track:
    t = scenario_pb2.Track(id=tid, object_type=1)
    for st in states:
        t.states.add(**st)
    return t


def _scenario(tracks: list[scenario_pb2.Track], steps: int) -> scenario_pb2.Scenario:
    s = scenario_pb2.Scenario(scenario_id="native", current_time_index=0, sdc_track_index=0)
    s.timestamps_seconds.extend(np.arange(steps) * 0.1)
    s.tracks.extend(tracks)
    line = s.map_features.add(id=1).road_line
    for k in range(30):
        line.polyline.add(x=0.3 * k, y=1.0, z=0.0)
    return s


def _state_record(payload: bytes) -> bytes:
    return b"\x1a" + bytes([len(payload)]) + payload


def test_states_and_points_are_the_numpy_ones(monkeypatch, womd_sample_file):
    raws = [next(iter_records(womd_sample_file)).data, *generate_scenario_bytes(4, 5)]
    for raw in raws:
        got, want = _decoded(raw), _numpy(monkeypatch, _decoded, raw)
        for a, b in zip(got, want, strict=True):
            assert a.dtype == b.dtype and a.tobytes() == b.tobytes()


def test_equal_length_states_of_other_layouts_decode_to_the_message_values(monkeypatch):
    # x set and y left out, then y set and x left out: records of one length, two layouts. The numpy
    # decoder leaves such a track to protobuf; the C one reads each record field by field
    s = _scenario([_track(4, [{"center_x": 1.5, "valid": True}, {"center_y": -2.0, "valid": True}, {}])], 3)
    raw = s.SerializeToString()
    assert _numpy(monkeypatch, wire_scenario.decode_scenario, raw) is None
    d = wire_scenario.decode_scenario(raw)
    want = [[st.center_x, st.center_y, st.center_z, st.length, st.width, st.height, st.heading, st.velocity_x,
             st.velocity_y, float(st.valid)] for st in s.tracks[0].states]
    np.testing.assert_array_equal(d.states[0], want)


@pytest.mark.parametrize("name,record", [
    ("bool valid 2", b"\x58\x02"),
    ("unknown field 12", b"\x60\x01"),
    ("double cut by the record's end", b"\x11" + b"\x00" * 4),
    ("float of the wrong wire type", b"\x29" + b"\x00" * 8),
])
def test_state_records_of_other_forms_are_left_to_protobuf(monkeypatch, name, record):
    s = _scenario([_track(4, [{"center_x": 1.0}, {}])], 3)
    raw = s.SerializeToString()
    good = _state_record(b"")  # the last, empty state record
    assert raw.count(good) >= 1
    cut = raw.rindex(good)
    track_len_at = raw.index(b"\x12")  # Scenario.tracks: one track, its length in one byte
    body = raw[track_len_at + 2 : cut] + _state_record(record)
    bad = raw[:track_len_at] + b"\x12" + bytes([len(body)]) + body + raw[cut + len(good):]
    assert native.track_states(np.frombuffer(bad, dtype=np.uint8), np.array([track_len_at + 6]),
                               np.array([track_len_at + 2 + len(body)]), 3) is None, name
    assert wire_scenario.decode_scenario(bad) is None, name
    assert _numpy(monkeypatch, wire_scenario.decode_scenario, bad) is None, name


def test_state_counts_must_fill_the_track():
    s = _scenario([_track(4, [{"center_x": 1.0}] * 3)], 3)
    raw = s.SerializeToString()
    u8 = np.frombuffer(raw, dtype=np.uint8)
    ids, types, first = wire_scenario._track_headers(raw, u8, wire_scenario._top_fields(raw)[0])
    end = np.array(wire_scenario._top_fields(raw)[0][1::2])
    assert native.track_states(u8, first, end, 3) is not None
    assert native.track_states(u8, first, end, 2) is None  # a state left over
    assert native.track_states(u8, first, end, 4) is None  # one state short
    assert native.track_states(u8, first, end - 1, 3) is None  # the last record cut


def test_point_records_of_other_forms_are_refused():
    rec = bytes([0x12, 27, 0x09]) + np.float64(1.0).tobytes() + b"\x11" + np.float64(2.0).tobytes() + b"\x19" \
        + np.float64(3.0).tobytes()
    u8 = np.frombuffer(rec * 2, dtype=np.uint8)
    one = (np.array([0]), np.array([2]), np.array([0x12], dtype=np.uint8))
    np.testing.assert_array_equal(native.map_points(u8, *one), [[1.0, 2.0, 3.0]] * 2)
    assert native.map_points(u8, one[0], one[1], np.array([0x0A], dtype=np.uint8)) is None  # another field
    assert native.map_points(u8, one[0], np.array([3]), one[2]) is None  # past the end
    for at in (1, 2, 11, 20):
        bad = bytearray(rec * 2)
        bad[29 + at] ^= 0x40
        assert native.map_points(np.frombuffer(bytes(bad), dtype=np.uint8), *one) is None, at


def test_prep_shards_are_the_numpy_shards_byte_for_byte(monkeypatch, womd_sample_file, tmp_path):
    records = [next(iter_records(womd_sample_file)).data, *generate_scenario_bytes(5, 9)]
    write_records(tmp_path / "in.tfrecord", records)
    run_prep(str(tmp_path / "in.tfrecord"), tmp_path / "native", "val", progress=False)
    _numpy(monkeypatch, lambda: run_prep(str(tmp_path / "in.tfrecord"), tmp_path / "numpy", "val", progress=False))
    shards = sorted(p.name for p in (tmp_path / "native").glob("*.shard"))
    assert shards == sorted(p.name for p in (tmp_path / "numpy").glob("*.shard")) and shards
    for name in [*shards, "manifest.json"]:
        assert (tmp_path / "native" / name).read_bytes() == (tmp_path / "numpy" / name).read_bytes(), name


def test_switch_values_are_checked(monkeypatch):
    monkeypatch.setenv(native.SWITCH, "fast")
    with pytest.raises(ValueError, match="FLOWS_PREP_KERNELS: expected one of"):
        native.library()


def test_without_a_compiler_prep_warns_once_and_decodes_with_numpy(monkeypatch, tmp_path, womd_sample_file):
    raw = next(iter_records(womd_sample_file)).data
    want = sf.scene_from_bytes(raw, "val")
    monkeypatch.setattr(native, "_state", {"tried": False, "lib": None, "reason": None})
    monkeypatch.setenv(c_library.CACHE_ENV, str(tmp_path / "cache"))
    monkeypatch.setenv("CC", "/nonexistent/cc")
    with pytest.warns(RuntimeWarning, match="C decoders are unavailable"):
        assert native.library() is None
    assert "/nonexistent/cc" in native.unavailable_reason()
    got = sf.scene_from_bytes(raw, "val")
    assert got.keys() == want.keys()
    for k, v in want.items():
        assert (got[k].tobytes() == v.tobytes()) if isinstance(v, np.ndarray) else got[k] == v, k
    assert not (tmp_path / "cache").exists() or not any((tmp_path / "cache").iterdir())


def test_wire_module_still_decodes_without_the_library(monkeypatch, womd_sample_file):
    # the numpy record decoder stays the reference of the C one: it must keep working on its own
    raw = next(iter_records(womd_sample_file)).data
    u8 = np.frombuffer(raw, dtype=np.uint8)
    tracks = wire_scenario._top_fields(raw)[0]
    _, _, first = wire_scenario._track_headers(raw, u8, tracks)
    bounds = wire.record_bounds(u8, first, np.full(len(first), 91), 0x1A)
    values = wire.decode_records(u8, bounds[0], bounds[1], wire.STATE_FIELDS, wire._STATE_TABLES)
    np.testing.assert_array_equal(values.reshape(len(first), 91, 10),
                                  native.track_states(u8, first, np.array(tracks[1::2]), 91))
