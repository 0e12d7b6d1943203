"""A serialized WOMD Scenario decoded without building its tracks and map features as messages.

The full `Scenario.FromString` of a real scene costs ~1.2 ms, most of it creating 7,500
`ObjectState` and 20,000 `MapPoint` messages that prep only reads back into arrays. Here the
top-level fields are walked once in Python; the light ones (id, timestamps, traffic lights, targets:
~40 KB) are parsed by protobuf as a Scenario without tracks and map features; track states and map
points are decoded from the bytes with numpy (`data_prep.wire`), feature headers all at once;
`decode_scenarios` decodes several scenes' tracks and maps in one pass of those numpy steps.

Only the layout protobuf writers produce is accepted (one-byte tags, fields in number order,
29-byte map points, enum values inside their enums); `decode_scenario` returns None for anything
else (and for corrupt bytes), and the caller parses the whole message instead, so the arrays are
exactly those the message accessors give.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from google.protobuf.message import DecodeError

from data_prep import native, wire
from data_prep.proto import scenario_pb2
from data_prep.womd import CROSSWALK, DRIVEWAY, ROAD_EDGE_BASE, ROAD_LINE_BASE, SPEED_BUMP, STOP_SIGN

# MapFeature oneof tag byte -> (kind code, tag of its point records)
_LANE, _ROAD_LINE, _ROAD_EDGE, _STOP_SIGN, _POLYGON = 1, 2, 3, 4, 5
_KIND_OF_TAG = np.zeros(256, dtype=np.int8)
_KIND_OF_TAG[[0x1A, 0x22, 0x2A, 0x3A, 0x42, 0x4A, 0x52]] = [_LANE, _ROAD_LINE, _ROAD_EDGE, _STOP_SIGN,
                                                            _POLYGON, _POLYGON, _POLYGON]
_POLYGON_CODE = {0x42: CROSSWALK, 0x4A: SPEED_BUMP, 0x52: DRIVEWAY}
# LaneCenter fields after the polyline (9..14, all length-delimited)
_LANE_TAIL_TAGS = np.zeros(256, dtype=bool)
_LANE_TAIL_TAGS[[0x4A, 0x52, 0x5A, 0x62, 0x6A, 0x72]] = True
_LANE_TAIL_TAG_SET = frozenset(np.flatnonzero(_LANE_TAIL_TAGS).tolist())
_RUN_WINDOW = 16  # point slots read per lane to find where its polyline ends (_lane_runs)
_PYTHON_TAILS = 16  # lanes left whose tail fields are walked in Python (_lane_tails_ok)
_NUM_LANE_TYPES, _NUM_ROAD_LINE_TYPES, _NUM_ROAD_EDGE_TYPES, _NUM_OBJECT_TYPES = 4, 9, 3, 5
_POINT_BYTES = 29  # tag, length 27, then x, y, z doubles with their one-byte tags
_POINT_HEADER_AT = np.array([1, 2, 11, 20])  # the length and the x, y, z tags
_POINT_HEADER = np.array([27, 0x09, 0x11, 0x19], dtype=np.uint8)


@dataclasses.dataclass
class WireScenario:
    """A Scenario's light fields as a message and its tracks and map as arrays."""

    light: scenario_pb2.Scenario  # every field but tracks and map_features
    track_ids: np.ndarray  # [T] int64
    object_types: np.ndarray  # [T] int64
    states: np.ndarray  # [T, S, 10] float64, columns of scenario_features.track_states
    map_xyz: np.ndarray  # [n, 3] float64, every feature's points concatenated
    map_counts: np.ndarray  # [F] int64 points per feature
    map_types: np.ndarray  # [F] int64 type code (-1: no geometry)
    map_ids: np.ndarray  # [F] int64
    map_is_polyline: np.ndarray  # [F] bool


def _top_fields(buf: bytes) -> tuple[list, list, bytes] | None:
    """Payload ranges of the tracks and map features (flat: start, end, start, end ...), and the other
    fields' bytes (None: not the simple layout)."""
    n, pos = len(buf), 0
    tracks, features, light = [], [], []
    light_start = 0  # where the light bytes not yet collected begin
    try:
        while pos < n:
            key = buf[pos]
            if key & 0x80:
                return None
            wire_type = key & 7
            if wire_type == 2:
                heavy = key == 0x12 or key == 0x42
                if heavy:
                    if pos > light_start:
                        light.append(buf[light_start:pos])
                    add = (tracks if key == 0x12 else features).append
                # a repeated field's elements are written one after another: walk the run in one loop
                while True:
                    # lengths of one or two bytes inline (a field under 16 KB), longer ones by the loop
                    length, pos = buf[pos + 1], pos + 2
                    if length & 0x80:
                        if buf[pos] & 0x80:
                            length, pos = wire._varint(buf, pos - 1)
                        else:
                            length, pos = (length & 0x7F) | (buf[pos] << 7), pos + 1
                    if heavy:
                        add(pos)
                        add(pos + length)
                    pos += length
                    if pos >= n or buf[pos] != key:
                        break
                if heavy:
                    light_start = pos
            elif wire_type == 0:
                pos += 1
                while buf[pos] & 0x80:
                    pos += 1
                pos += 1
            elif wire_type == 1:
                pos += 9
            elif wire_type == 5:
                pos += 5
            else:
                return None
    except IndexError:
        return None
    if pos != n:
        return None
    if n > light_start:
        light.append(buf[light_start:n])
    return tracks, features, b"".join(light)


def _int32(value: int) -> int:
    """A varint read as protobuf reads an int32 field (low 32 bits, two's complement)."""
    value &= 0xFFFFFFFF
    return value - (1 << 32) if value >> 31 else value


def _track_header(buf: bytes, start: int, end: int) -> tuple[int, int, int] | None:
    """Id, object type and the offset of the first state record of the track at buf[start:end], field by field."""
    pos, tid, otype = start, 0, 0
    while pos < end and buf[pos] != 0x1A:
        key = buf[pos]
        if key not in (0x08, 0x10):
            return None
        value, pos = buf[pos + 1], pos + 2
        if value & 0x80:
            value, pos = wire._varint(buf, pos - 1)
        if key == 0x08:
            tid = _int32(value)
        else:
            otype = value
    if pos >= end or otype >= _NUM_OBJECT_TYPES:
        return None
    return tid, otype, pos


def _track_headers(buf: bytes, u8: np.ndarray, tracks: list) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Per track (payload ranges, flat): id, object type and the offset of its first state record [T] int64 (None: another layout).

    The layout protobuf writes (id, then type, then the states) is read for all tracks at once; any
    other track is walked field by field."""
    fr = np.array(tracks, dtype=np.int64)
    s, e = fr[0::2], fr[1::2]
    ids = np.zeros(len(s), dtype=np.int64)
    types = np.zeros(len(s), dtype=np.int64)
    firsts = np.zeros(len(s), dtype=np.int64)
    last = len(u8) - 1
    iv = _varints(u8, np.minimum(s + 1, last), 10)
    if iv is not None:
        p = s + 1 + iv[1]  # the type's tag
        fast = ((p + 2 < e) & (u8[np.minimum(s, last)] == 0x08) & (u8[np.minimum(p, last)] == 0x10)
                & (u8[np.minimum(p + 1, last)] < _NUM_OBJECT_TYPES) & (u8[np.minimum(p + 2, last)] == 0x1A))
        # an int32 field reads the low 32 bits of its varint, two's complement
        ids[fast] = (iv[0][fast] & np.uint64(0xFFFFFFFF)).astype(np.uint32).view(np.int32)
        types[fast] = u8[p[fast] + 1]
        firsts[fast] = p[fast] + 2
    else:
        fast = np.zeros(len(s), dtype=bool)
    for k in np.flatnonzero(~fast).tolist():
        header = _track_header(buf, int(s[k]), int(e[k]))
        if header is None:
            return None
        ids[k], types[k], firsts[k] = header
    return ids, types, firsts


def _track_arrays(buf: bytes, u8: np.ndarray, tracks: list, num_steps: int) -> tuple | None:
    """Track ids [T], object types [T], states [T, S, 10] when every track (flat payload ranges) holds exactly
    `num_steps` states."""
    if not tracks or num_steps < 1:
        return None
    headers = _track_headers(buf, u8, tracks)
    if headers is None:
        return None
    ids, types, first = headers
    if native.library() is not None:  # the same checks and values in one pass (data_prep.native)
        states = native.track_states(u8, first, np.array(tracks[1::2], dtype=np.int64), num_steps)
        return None if states is None else (ids, types, states)
    bounds = wire.record_bounds(u8, first, np.full(len(first), num_steps), 0x1A)
    if bounds is None:
        return None
    # the last state must end its track: no more states, no fields after them
    if not (bounds[1][num_steps - 1 :: num_steps] == np.array(tracks[1::2], dtype=np.int64)).all():
        return None
    values = wire.decode_records(u8, bounds[0], bounds[1], wire.STATE_FIELDS, wire._STATE_TABLES)
    if values is None:
        return None
    return ids, types, values.reshape(len(first), num_steps, 10)


def _varints(u8: np.ndarray, pos: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray] | None:
    """Varints starting at `pos` (at most `width` bytes): uint64 values and byte lengths (None: longer)."""
    idx = np.minimum(pos[:, None] + np.arange(width), len(u8) - 1)
    w = u8[idx]
    stop = w < 0x80
    if not stop.any(axis=1).all():
        return None
    length = stop.argmax(axis=1) + 1
    digits = np.where(np.arange(width) < length[:, None], w & 0x7F, 0).astype(np.uint64)
    values = (digits << (np.uint64(7) * np.arange(width, dtype=np.uint64))).sum(axis=1, dtype=np.uint64)
    return values, length


def _small_field(u8: np.ndarray, cur: np.ndarray, end: np.ndarray, tag: int, skip: int | None) -> tuple[np.ndarray, np.ndarray] | None:
    """Where u8[cur] is `tag` (and cur < end): a one-byte varint value (skip None) or `skip` payload bytes; cursors after it."""
    at = (cur < end) & (u8[np.minimum(cur, len(u8) - 1)] == tag)
    value = np.zeros(len(cur), dtype=np.int64)
    if not at.any():
        return value, cur
    if skip is None:
        v = u8[cur[at] + 1]
        if (v & 0x80).any():
            return None  # enums and bools here are one byte
        value[at] = v
        return value, np.where(at, cur + 2, cur)
    return value, np.where(at, cur + 1 + skip, cur)


def _first_non_point(u8: np.ndarray, cur: np.ndarray, cap: np.ndarray) -> np.ndarray:
    """Per lane, how many of the `cap` 29-byte slots from `cur` look like polyline points (tag 0x42) before the first that does not."""
    total = int(cap.sum())
    if total == 0:
        return cap.copy()
    rank = np.arange(total) - np.repeat(np.cumsum(cap) - cap, cap)
    pos = np.repeat(cur, cap) + _POINT_BYTES * rank
    ok = (u8[pos] == 0x42) & (u8[pos + 1] == 27) & (u8[pos + 2] == 0x09)
    first_bad = np.where(ok, np.iinfo(np.int64).max, rank)
    starts = np.cumsum(cap) - cap
    has = cap > 0
    runs = cap.copy()
    runs[has] = np.minimum(np.minimum.reduceat(first_bad, starts[has]), cap[has])
    return runs


def _lane_runs(u8: np.ndarray, cur: np.ndarray, end: np.ndarray) -> np.ndarray:
    """Number of consecutive 29-byte polyline records (tag 0x42) from each cursor before its end.

    A lane's fields after its polyline take a few hundred bytes, so the run ends among the last
    `_RUN_WINDOW` slots: those are read, and a lane's whole run only when its window starts past the
    run's end. (Slots before the window are taken for points here; `_points` checks every one.)"""
    cap = (end - cur) // _POINT_BYTES
    lo = np.maximum(cap - _RUN_WINDOW, 0)
    runs = lo + _first_non_point(u8, cur + _POINT_BYTES * lo, cap - lo)
    longer = (runs == lo) & (lo > 0)
    if longer.any():
        runs[longer] = _first_non_point(u8, cur[longer], cap[longer])
    return runs


def _tail_ok(buf: bytes, pos: int, end: int) -> bool:
    """`_lane_tails_ok` for one lane, field by field."""
    while pos < end:
        if buf[pos] not in _LANE_TAIL_TAG_SET:
            return False
        length, pos = buf[pos + 1], pos + 2
        if length & 0x80:
            if buf[pos] & 0x80:
                return False
            length, pos = (length & 0x7F) | (buf[pos] << 7), pos + 1
        pos += length
    return pos == end


def _lane_tails_ok(buf: bytes, u8: np.ndarray, cur: np.ndarray, end: np.ndarray) -> bool:
    """True when the bytes from each cursor to its end are length-delimited LaneCenter fields 9..14 only.

    One field of every lane per numpy step; the last few lanes (those with the most fields) in Python."""
    if (cur > end).any():
        return False
    last = len(u8) - 1
    while True:
        live = cur < end
        if np.count_nonzero(live) <= _PYTHON_TAILS:
            return all(_tail_ok(buf, c, e) for c, e in zip(cur[live].tolist(), end[live].tolist(), strict=True))
        c, e = cur[live], end[live]
        if not _LANE_TAIL_TAGS[u8[c]].all():
            return False
        # lengths of one or two varint bytes (a field under 16 KB)
        l1 = u8[np.minimum(c + 1, last)].astype(np.int64)
        two = l1 >= 0x80
        l2 = u8[np.minimum(c + 2, last)].astype(np.int64)
        if (two & (l2 >= 0x80)).any():
            return False
        nxt = c + 2 + two + np.where(two, (l1 & 0x7F) | (l2 << 7), l1)
        if (nxt > e).any():
            return False
        cur = cur.copy()
        cur[live] = nxt


def _stop_sign_points(buf: bytes, starts: np.ndarray, ends: np.ndarray) -> np.ndarray | None:
    """Offsets of each stop sign's position record (after its lane ids), or None for another layout."""
    out = []
    for start, end in zip(starts.tolist(), ends.tolist(), strict=True):
        pos = start
        while pos < end and buf[pos] in (0x08, 0x0A):  # lane ids: unpacked varints or packed runs
            key = buf[pos]
            value, pos = wire._varint(buf, pos + 1)
            if key == 0x0A:
                pos += value
        if end - pos != _POINT_BYTES:
            return None  # no position, or fields after it
        out.append(pos)
    return np.array(out, dtype=np.int64)


def _map_arrays(buf: bytes, u8: np.ndarray, features: list) -> tuple | None:
    """Points [n, 3], counts [F], type codes [F], ids [F], is-polyline [F] of the map features (flat payload
    ranges; None: another layout)."""
    nf = len(features) // 2
    if nf == 0:
        z = np.zeros(0, dtype=np.int64)
        return np.zeros((0, 3)), z, z.copy(), z.copy(), np.zeros(0, dtype=bool)
    fr = np.array(features, dtype=np.int64)
    s, e = fr[0::2], fr[1::2]
    size = len(u8)
    if not ((s < e) & (u8[np.minimum(s, size - 1)] == 0x08)).all():
        return None  # every feature starts with its id
    iv = _varints(u8, s + 1, 10)
    if iv is None:
        return None
    ids = iv[0].view(np.int64)
    c = s + 1 + iv[1]
    if (c > e).any():
        return None  # an id running past its feature (protobuf: truncated)
    has = c < e  # False: a feature without geometry
    tag = u8[np.minimum(c, size - 1)]
    kind = np.where(has, _KIND_OF_TAG[tag], 0)
    if (has & (kind == 0)).any():
        return None
    lv = _varints(u8, np.minimum(c + 1, size - 1), 5)
    if lv is None:
        return None
    ss = c + 1 + lv[1]
    se = ss + lv[0].astype(np.int64)
    if not (se[has] == e[has]).all():
        return None  # the oneof must be the feature's last field
    types = np.full(nf, -1, dtype=np.int64)
    counts = np.zeros(nf, dtype=np.int64)
    first = np.zeros(nf, dtype=np.int64)
    rec_tag = np.zeros(nf, dtype=np.uint8)
    # road lines and edges: optional type (field 1), then polyline records (field 2) to the end
    for k, base, ntypes in ((_ROAD_LINE, ROAD_LINE_BASE, _NUM_ROAD_LINE_TYPES),
                            (_ROAD_EDGE, ROAD_EDGE_BASE, _NUM_ROAD_EDGE_TYPES)):
        sel = np.flatnonzero(kind == k)
        if not len(sel):
            continue
        tv = _small_field(u8, ss[sel], se[sel], 0x08, None)
        if tv is None or (tv[0] >= ntypes).any():
            return None
        rest = se[sel] - tv[1]
        if (rest < 0).any() or (rest % _POINT_BYTES).any():
            return None
        types[sel], first[sel], rec_tag[sel], counts[sel] = base + tv[0], tv[1], 0x12, rest // _POINT_BYTES
    # polygons: polygon records (field 1) only
    sel = np.flatnonzero(kind == _POLYGON)
    if len(sel):
        if ((se[sel] - ss[sel]) % _POINT_BYTES).any():
            return None
        types[sel] = [_POLYGON_CODE[int(t)] for t in tag[sel]]
        first[sel], rec_tag[sel], counts[sel] = ss[sel], 0x0A, (se[sel] - ss[sel]) // _POINT_BYTES
    # stop signs: lane ids (field 1), then the position (field 2)
    sel = np.flatnonzero(kind == _STOP_SIGN)
    if len(sel):
        pos = _stop_sign_points(buf, ss[sel], se[sel])
        if pos is None:
            return None
        types[sel], first[sel], rec_tag[sel], counts[sel] = STOP_SIGN, pos, 0x12, 1
    # lanes: speed limit (1), type (2), interpolating (3), polyline (8), then fields 9..14
    sel = np.flatnonzero(kind == _LANE)
    if len(sel):
        cur, end = ss[sel], se[sel]
        cur = np.where((cur < end) & (u8[np.minimum(cur, size - 1)] == 0x09), cur + 9, cur)
        tv = _small_field(u8, cur, end, 0x10, None)
        if tv is None or (tv[0] >= _NUM_LANE_TYPES).any():
            return None
        bv = _small_field(u8, tv[1], end, 0x18, None)
        if bv is None:
            return None
        cur = bv[1]
        if (cur > end).any():
            return None
        runs = _lane_runs(u8, cur, end)
        if not _lane_tails_ok(buf, u8, cur + _POINT_BYTES * runs, end):
            return None
        types[sel], first[sel], rec_tag[sel], counts[sel] = tv[0], cur, 0x42, runs
    xyz = _points(buf, first, counts, rec_tag)
    if xyz is None:
        return None
    return xyz, counts, types, ids, (kind >= _LANE) & (kind <= _ROAD_EDGE)


def _points(buf: bytes, first: np.ndarray, counts: np.ndarray, rec_tag: np.ndarray) -> np.ndarray | None:
    """x, y, z [sum(counts), 3] of the runs of 29-byte point records from `first` (None: a record of another form)."""
    total = int(counts.sum())
    if total == 0:
        return np.zeros((0, 3))
    if int((first + _POINT_BYTES * counts).max()) > len(buf):
        return None
    if native.library() is not None:  # the same checks and values in one pass (data_prep.native)
        return native.map_points(np.frombuffer(buf, dtype=np.uint8), first, counts, rec_tag)
    # one slice per feature: the runs are contiguous, so joining them is one pass over the bytes
    # (slices of a memoryview: no intermediate bytes object per run)
    runs = b"".join(map(memoryview(buf).__getitem__, map(slice, first.tolist(), (first + _POINT_BYTES * counts).tolist())))
    rec = np.frombuffer(runs, dtype=np.uint8).reshape(total, _POINT_BYTES)
    if not ((rec[:, _POINT_HEADER_AT] == _POINT_HEADER).all()
            and (rec[:, 0] == np.repeat(rec_tag, counts)).all()):
        return None
    # x, y, z are the doubles at bytes 3, 12 and 21 of each record (one strided copy)
    return np.ascontiguousarray(np.ndarray(shape=(total, 3), dtype="<f8", buffer=runs, offset=3, strides=(_POINT_BYTES, 9)))


def _light(raw: bytes) -> tuple[list, list, scenario_pb2.Scenario] | None:
    """The track and map feature payload ranges of `raw` and its light fields parsed (None: not the simple layout)."""
    top = _top_fields(raw)
    if top is None:
        return None
    tracks, features, light_bytes = top
    try:
        return tracks, features, scenario_pb2.Scenario.FromString(light_bytes)
    except DecodeError:
        return None  # the full parse reports it


def _arrays(buf: bytes, tracks: list, features: list, num_steps: int) -> tuple | None:
    """`_track_arrays` and `_map_arrays` of the ranges of `buf` (None: a layout left to protobuf)."""
    u8 = np.frombuffer(buf, dtype=np.uint8)
    try:
        track = _track_arrays(buf, u8, tracks, num_steps)
        if track is None:
            return None
        geometry = _map_arrays(buf, u8, features)
    except (IndexError, ValueError):
        return None  # truncated or inconsistent bytes (a read past the end, a negative count)
    return None if geometry is None else (track, geometry)


def _alone(raw: bytes, top: tuple[list, list, scenario_pb2.Scenario]) -> WireScenario | None:
    """The scenario in `raw` from its `_light` result `top` (None: a layout left to protobuf)."""
    tracks, features, light = top
    arrays = _arrays(raw, tracks, features, len(light.timestamps_seconds))
    return None if arrays is None else WireScenario(light, *arrays[0], *arrays[1])


def decode_scenario(raw: bytes) -> WireScenario | None:
    """The scenario in `raw`, its tracks and map as arrays (None: a layout or value this reader leaves to protobuf)."""
    top = _light(raw)
    return None if top is None else _alone(raw, top)


def decode_scenarios(raws: list[bytes]) -> list[WireScenario | None]:
    """`decode_scenario` of each of `raws`, the tracks and maps of scenes with equal step counts decoded together.

    The numpy steps cost about as much for one scene as for many (~200 calls on arrays of a few
    hundred to 20,000 elements), so the scenes' bytes are joined and their ranges decoded at once.
    Every check of the decoders bounds a record by its own track or feature, so a joined decode
    that succeeds gives each scene the arrays of its own; where it does not (a scene of another
    layout), each scene is decoded alone, and the results are always `decode_scenario`'s."""
    out: list[WireScenario | None] = [None] * len(raws)
    groups: dict[int, list] = {}
    for k, raw in enumerate(raws):
        top = _light(raw)
        if top is not None:
            groups.setdefault(len(top[2].timestamps_seconds), []).append((k, top))
    for num_steps, members in groups.items():
        if len(members) == 1:
            k, top = members[0]
            out[k] = _alone(raws[k], top)
            continue
        bases = np.cumsum([0] + [len(raws[k]) for k, _ in members[:-1]]).tolist()
        tracks = np.concatenate([np.array(t, dtype=np.int64) + b for b, (_, (t, _, _)) in zip(bases, members, strict=True)])
        features = np.concatenate([np.array(f, dtype=np.int64) + b for b, (_, (_, f, _)) in zip(bases, members, strict=True)])
        arrays = _arrays(b"".join(raws[k] for k, _ in members), tracks.tolist(), features.tolist(), num_steps)
        if arrays is None:
            for k, top in members:
                out[k] = _alone(raws[k], top)
            continue
        (ids, types, states), (xyz, counts, mtypes, mids, poly) = arrays
        t0 = f0 = p0 = 0
        for k, (t, f, light) in members:
            t1, f1 = t0 + len(t) // 2, f0 + len(f) // 2
            p1 = p0 + int(counts[f0:f1].sum())
            out[k] = WireScenario(light, ids[t0:t1], types[t0:t1], states[t0:t1], xyz[p0:p1], counts[f0:f1],
                                  mtypes[f0:f1], mids[f0:f1], poly[f0:f1])
            t0, f0, p0 = t1, f1, p1
    return out
