"""Serialise a synthetic scene as WOMD `Scenario` protobuf bytes.

The bulky repeated messages (track states, map points) have a fixed wire size, so they are laid
out with numpy structured arrays instead of one Python call per message; the small fields go
through the protobuf runtime. Fields are emitted in field-number order, so parsing the bytes and
serialising them again gives the same bytes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from data_prep.proto import map_pb2, scenario_pb2

# ObjectState: center_x/y/z (double, fields 2-4), length..velocity_y (float, 5-10), valid (bool, 11)
_STATE_DTYPE = np.dtype(
    [("tag", "u1"), ("len", "u1")]
    + [(f"t{k}", "u1") if i % 2 == 0 else (f"f{k}", "<f8" if k <= 4 else "<f4")
       for k in range(2, 11) for i in range(2)]
    + [("t11", "u1"), ("valid", "u1")]
)
_POINT_DTYPE = np.dtype([("tag", "u1"), ("len", "u1"), ("tx", "u1"), ("x", "<f8"), ("ty", "u1"), ("y", "<f8"),
                         ("tz", "u1"), ("z", "<f8")])
STATE_FIELDS = ("center_x", "center_y", "center_z", "length", "width", "height", "heading", "velocity_x",
                "velocity_y")


def _varint(n: int) -> bytes:
    n &= (1 << 64) - 1
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def _field(number: int, payload: bytes) -> bytes:
    """A length-delimited field."""
    return _varint((number << 3) | 2) + _varint(len(payload)) + payload


def encode_states(values: np.ndarray, valid: np.ndarray, field_number: int = 3) -> bytes:
    """Repeated ObjectState field from values [T, 9] (STATE_FIELDS order) and valid [T]."""
    rec = np.zeros(len(valid), dtype=_STATE_DTYPE)
    rec["tag"] = (field_number << 3) | 2
    rec["len"] = _STATE_DTYPE.itemsize - 2
    for k in range(2, 11):
        rec[f"t{k}"] = (k << 3) | (1 if k <= 4 else 5)
        rec[f"f{k}"] = values[:, k - 2]
    rec["t11"] = 11 << 3
    rec["valid"] = valid
    return rec.tobytes()


def encode_points(xyz: np.ndarray, field_number: int) -> bytes:
    """Repeated MapPoint field from xyz [n, 3]."""
    rec = np.zeros(len(xyz), dtype=_POINT_DTYPE)
    rec["tag"] = (field_number << 3) | 2
    rec["len"] = _POINT_DTYPE.itemsize - 2
    rec["tx"], rec["ty"], rec["tz"] = 0x09, 0x11, 0x19
    rec["x"], rec["y"], rec["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    return rec.tobytes()


@dataclass
class TrackData:
    """One track: id, WOMD type, states [91, 9] and validity [91]."""

    id: int
    object_type: int
    values: np.ndarray
    valid: np.ndarray


@dataclass
class ScenarioData:
    """A whole synthetic scenario in the global frame, ready to serialise."""

    scenario_id: str
    timestamps: np.ndarray
    current_time_index: int
    tracks: list[TrackData]
    sdc_track_index: int
    objects_of_interest: list[int]
    tracks_to_predict: list[tuple[int, int]]  # (track index, difficulty)
    map_features: list[bytes] = field(default_factory=list)  # serialised MapFeature messages
    dynamic_states: list[list[tuple[int, int, np.ndarray]]] = field(default_factory=list)  # per step


def encode_lane(feature_id: int, xyz: np.ndarray, lane_type: int, speed_limit_mph: float, interpolating: bool,
                entry: list[int], exit_: list[int]) -> bytes:
    """MapFeature with a LaneCenter."""
    head = map_pb2.LaneCenter(speed_limit_mph=speed_limit_mph, type=lane_type, interpolating=interpolating)
    tail = map_pb2.LaneCenter(entry_lanes=entry, exit_lanes=exit_)
    body = head.SerializeToString() + encode_points(xyz, 8) + tail.SerializeToString()
    return _varint(0x08) + _varint(feature_id) + _field(3, body)


def encode_polyline_feature(feature_id: int, oneof_field: int, type_value: int, xyz: np.ndarray) -> bytes:
    """MapFeature with a RoadLine (oneof field 4) or RoadEdge (field 5): type then polyline (field 2)."""
    body = _varint(0x08) + _varint(type_value) + encode_points(xyz, 2)
    return _varint(0x08) + _varint(feature_id) + _field(oneof_field, body)


def encode_crosswalk(feature_id: int, xyz: np.ndarray) -> bytes:
    """MapFeature with a Crosswalk polygon."""
    return _varint(0x08) + _varint(feature_id) + _field(8, encode_points(xyz, 1))


def encode_stop_sign(feature_id: int, lanes: list[int], position: np.ndarray) -> bytes:
    """MapFeature with a StopSign."""
    msg = map_pb2.MapFeature(id=feature_id)
    msg.stop_sign.lane.extend(lanes)
    msg.stop_sign.position.x, msg.stop_sign.position.y, msg.stop_sign.position.z = (float(v) for v in position)
    return msg.SerializeToString()


def encode_scenario(data: ScenarioData) -> bytes:
    """Serialised Scenario (fields in number order: 1, 2, 4, 5, 6, 7, 8, 10, 11)."""
    head = scenario_pb2.Scenario(timestamps_seconds=data.timestamps.tolist()).SerializeToString()
    tracks = b"".join(
        _field(2, _varint(0x08) + _varint(t.id) + _varint(0x10) + _varint(t.object_type)
               + encode_states(t.values, t.valid))
        for t in data.tracks
    )
    mid = scenario_pb2.Scenario(objects_of_interest=data.objects_of_interest, scenario_id=data.scenario_id,
                                sdc_track_index=data.sdc_track_index)
    cache: dict[tuple[int, int], bytes] = {}
    dms = []
    for step in data.dynamic_states:
        parts = []
        for lane, state, stop_point in step:
            key = (lane, state)
            if key not in cache:
                xyz = np.asarray(stop_point, dtype=np.float64)[None]
                cache[key] = _field(1, _varint(0x08) + _varint(lane) + _varint(0x10) + _varint(state)
                                    + encode_points(xyz, 3))
            parts.append(cache[key])
        dms.append(_field(7, b"".join(parts)))
    maps = b"".join(_field(8, f) for f in data.map_features)
    tail = scenario_pb2.Scenario(current_time_index=data.current_time_index)
    for index, difficulty in data.tracks_to_predict:
        tail.tracks_to_predict.add(track_index=index, difficulty=difficulty)
    return head + tracks + mid.SerializeToString() + b"".join(dms) + maps + tail.SerializeToString()
