"""WOMD Scenario -> scene record (docs/contracts.md section 2), vectorised with numpy.

Frames: origin at the SDC's position at the current step, x along its heading;
`p_scene = R(-h0) (p_global - xy0)` computed in float64. z stays in the global frame (the origin
holds only x0, y0, h0). Invalid steps hold zeros and are flagged invalid.

Scene-frame x, y are rounded once, from float64, to whole micrometres (int32, the shards' fixed
point, `data_prep.shards`): the record carries those integers as `history_xy_um`, `future_xy_um`,
`box_future_xy_um`, `map_points_xy_um`, and its float32 x, y are `shards.xy_to_float32` of them, so
a shard gives back exactly these float32 arrays and `flows prep dump` the float64 positions to
0.5e-6 m. A scene-frame x or y beyond +-2147.48 m is a SceneError (names scenario, field, value).

Map segments (P = 20 points): WOMD polylines are sampled about every 0.5 m. Lane centres, road
lines and road edges are cut into pieces where two consecutive points are more than `gap_m`
(5 m) apart, then thinned to about `spacing_m` (1 m): a point is kept when its arc length along
the piece enters a new `spacing_m` bin, and the first and last point of every piece are always
kept (so kept points are a subset of the raw points and ends are exact). Each piece is cut into
segments of up to P points that share their end point with the next segment (so a polyline stays
connected). 1 m spacing makes a segment about 19 m long and keeps a real scene's ~20k points in
~550 segments (~130 KB of float32 points), which is what lets a scene fit the 300 KB budget.
Crosswalk / speed-bump / driveway polygons keep all their corners and are closed (first point
repeated at the end); a stop sign is a one-point segment. When there are more than
`max_map_segments` segments, the ones nearest (closest valid point) to any target's current
position are kept, in their original order.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from data_prep import native, shards, wire
from data_prep.proto import scenario_pb2
from data_prep.wire_scenario import WireScenario, decode_scenario
from data_prep.womd import (  # noqa: F401  (NUM_STEPS, HISTORY_STEPS, NUM_MAP_TYPES: read here by callers)
    CROSSWALK,
    CURRENT_INDEX,
    DRIVEWAY,
    FUTURE_STEPS,
    HISTORY_STEPS,
    NUM_MAP_TYPES,
    NUM_STEPS,
    ROAD_EDGE_BASE,
    ROAD_LINE_BASE,
    SPEED_BUMP,
    STOP_SIGN,
)

BOX_STEPS = np.arange(15, 91, 5)  # 2 Hz steps 15, 20, ..., 90 (overlap metric)
POINTS_PER_SEGMENT = 20


_POLYLINE_TAG = {"lane": 0x42, "road_line": 0x12, "road_edge": 0x12}  # LaneCenter.polyline = 8, others = 2
_POLYGON_TAG = 0x0A  # Crosswalk / SpeedBump / Driveway polygon = 1
_POLYGON_TYPES = {"crosswalk": CROSSWALK, "speed_bump": SPEED_BUMP, "driveway": DRIVEWAY}


class SceneError(ValueError):
    """A scenario that cannot become a scene record (names the scenario and what is wrong)."""


def _wrap(angle: np.ndarray) -> np.ndarray:
    return (angle + np.pi) % (2.0 * np.pi) - np.pi


# ---------------------------------------------------------------- tracks


def _states_slow(tracks) -> np.ndarray:
    return np.array(
        [
            [
                (s.center_x, s.center_y, s.center_z, s.length, s.width, s.height, s.heading,
                 s.velocity_x, s.velocity_y, float(s.valid))
                for s in track.states
            ]
            for track in tracks
        ],
        dtype=np.float64,
    ).reshape(len(tracks), -1, 10)


def track_states(tracks, num_steps: int, raw: bytes | None = None, ranges=None) -> np.ndarray:
    """All tracks' states as float64 [num_tracks, num_steps, 10]: x, y, z, l, w, h, heading, vx, vy, valid.

    With `raw` (the serialized Scenario) and `ranges` (each track's byte range in it), the states
    are decoded from those bytes; otherwise each track is re-serialized first.
    """
    if raw is not None and ranges is not None:
        buf = raw
        firsts = np.array([wire.skip_to_field(raw, 0x1A, a, b) for a, b in ranges], dtype=np.int64)
    else:
        bufs = [t.SerializeToString() for t in tracks]
        offsets = np.cumsum([len(b) for b in bufs]) - np.array([len(b) for b in bufs])
        firsts = np.array([wire.skip_to_field(b, 0x1A) for b in bufs], dtype=np.int64)
        firsts = np.where(firsts >= 0, firsts + offsets, -1)
        buf = b"".join(bufs)
    if len(firsts) and (firsts >= 0).all():
        u8 = np.frombuffer(buf, dtype=np.uint8)
        bounds = wire.record_bounds(u8, firsts, np.full(len(firsts), num_steps), 0x1A)
        if bounds is not None:
            values = wire.decode_records(u8, bounds[0], bounds[1], wire.STATE_FIELDS, wire._STATE_TABLES)
            if values is not None:
                return values.reshape(len(firsts), num_steps, 10)
    return _states_slow(tracks)


def scenario_ranges(raw: bytes, scenario) -> tuple[list, list] | None:
    """Byte ranges of the tracks and map features inside `raw`, or None when raw does not match scenario."""
    fields = wire.field_ranges(raw)
    if fields is None:
        return None
    tracks = [(a, b) for f, a, b in fields if f == 2]
    features = [(a, b) for f, a, b in fields if f == 8]
    if len(tracks) != len(scenario.tracks) or len(features) != len(scenario.map_features):
        return None
    return tracks, features


# ---------------------------------------------------------------- map


def _points_slow(points) -> np.ndarray:
    return np.array([(p.x, p.y, p.z) for p in points], dtype=np.float64).reshape(-1, 3)


def _ranges(offsets: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Concatenation of arange(o, o + c) for each (o, c)."""
    total = int(counts.sum())
    return np.repeat(offsets - np.cumsum(counts) + counts, counts) + np.arange(total)


_FIELD_OF_KIND = {"lane": 3, "road_line": 4, "road_edge": 5, "stop_sign": 7, "crosswalk": 8,
                  "speed_bump": 9, "driveway": 10}


def _feature_type(kind: str | None, sub: Any) -> tuple[int, Any]:
    """Type code (-1: no geometry) and point list (None: a stop sign or no geometry) of one feature."""
    if kind == "lane":
        return sub.type, sub.polyline
    if kind == "road_line":
        return ROAD_LINE_BASE + sub.type, sub.polyline
    if kind == "road_edge":
        return ROAD_EDGE_BASE + sub.type, sub.polyline
    if kind in _POLYGON_TYPES:
        return _POLYGON_TYPES[kind], sub.polygon
    if kind == "stop_sign":
        return STOP_SIGN, None
    return -1, None  # feature without geometry: dropped


def _first_in_raw(raw: bytes, byte_range: tuple[int, int], kind: str) -> int:
    """Offset in `raw` of a feature's first point record (-1: not where the bulk decoders look)."""
    tag = _POLYLINE_TAG.get(kind, _POLYGON_TAG)
    sub_fields = wire.field_ranges(raw, *byte_range)
    if sub_fields and sub_fields[0][0] == _FIELD_OF_KIND[kind]:
        return wire.skip_to_field(raw, tag, sub_fields[0][1], sub_fields[0][2])
    return -1


def _scan_features(map_features: Any, raw: bytes | None, ranges: Any) -> tuple[
    list, list, np.ndarray, np.ndarray, np.ndarray, np.ndarray, bytes
]:
    """Per feature kind, sub-message, type code, id, first point record's offset (-1: none) and point count; the bytes offsets point into."""
    kinds, subs, bufs, firsts, counts = [], [], [], [], []
    sum_len = 0
    types = np.zeros(len(map_features), dtype=np.int64)
    ids = np.zeros(len(map_features), dtype=np.int64)
    for i, feature in enumerate(map_features):
        kind = feature.WhichOneof("feature_data")
        ids[i] = feature.id
        sub = getattr(feature, kind) if kind else None
        types[i], pts = _feature_type(kind, sub)
        kinds.append(kind)
        subs.append(sub)
        if pts is None or not len(pts):
            firsts.append(-1)
            counts.append(1 if kind == "stop_sign" else 0)
            continue
        counts.append(len(pts))
        if raw is not None:
            firsts.append(_first_in_raw(raw, ranges[i], kind))
            continue
        b = sub.SerializeToString()
        bufs.append(b)
        first = wire.skip_to_field(b, _POLYLINE_TAG.get(kind, _POLYGON_TAG))
        firsts.append(first + sum_len if first >= 0 else -1)
        sum_len += len(b)
    joined = raw if raw is not None else b"".join(bufs)
    return (kinds, subs, types, ids, np.array(firsts, dtype=np.int64), np.array(counts, dtype=np.int64), joined)


def _decode_group(joined: bytes, u8: np.ndarray, first: np.ndarray, count: np.ndarray, tag: int) -> np.ndarray | None:
    """Points [sum(count), 3] of point records with one tag: uniform fast decoder, else the general one (None: neither fits)."""
    gv = wire.decode_uniform_points(joined, first, count, tag)
    if gv is not None:
        return gv
    gb = wire.record_bounds(u8, first, count, tag)
    return None if gb is None else wire.decode_records(u8, gb[0], gb[1], wire.POINT_FIELDS, wire._POINT_TABLES)


def _decode_bulk(joined: bytes, firsts: np.ndarray, counts: np.ndarray, row0: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """Decode the point records at `firsts` into rows of `xyz`, one group per tag; which features were filled."""
    done = np.zeros(len(firsts), dtype=bool)
    sel = np.nonzero(firsts >= 0)[0]
    if not len(sel):
        return done
    u8 = np.frombuffer(joined, dtype=np.uint8)
    tags = u8[firsts[sel]]
    # lanes and polygons use different tags; the decoders check one tag, so group by it
    for tag in np.unique(tags):
        feats = sel[np.nonzero(tags == tag)[0]]
        gv = _decode_group(joined, u8, firsts[feats], counts[feats], int(tag))
        if gv is None:
            continue  # that group falls back to the attribute path
        xyz[_ranges(row0[feats], counts[feats])] = gv
        done[feats] = True
    return done


def _fill_slow(xyz: np.ndarray, row0: np.ndarray, counts: np.ndarray, kinds: list, subs: list, done: np.ndarray) -> None:
    """Points of the features not bulk-decoded (stop signs, fall-backs), read from the messages' attributes."""
    for i in np.nonzero(~done & (counts > 0))[0]:
        kind, sub = kinds[i], subs[i]
        if kind == "stop_sign":
            p = sub.position
            xyz[row0[i]] = (p.x, p.y, p.z)
        else:
            xyz[row0[i] : row0[i] + counts[i]] = _points_slow(
                sub.polygon if kind in _POLYGON_TYPES else sub.polyline)


def map_geometry(
    map_features, raw: bytes | None = None, ranges=None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """All features' raw geometry, concatenated: float64 points [n, 3], points per feature [F],
    type code [F] (-1: no geometry), feature id [F], is-polyline flag [F].

    With `raw` (the serialized Scenario) and `ranges` (each MapFeature's byte range in it), points
    are decoded from those bytes; otherwise each feature is re-serialized first."""
    if raw is not None and (ranges is None or len(ranges) != len(map_features)):
        raw = None
    kinds, subs, types, ids, firsts, counts, joined = _scan_features(map_features, raw, ranges)
    row0 = np.cumsum(counts) - counts
    xyz = np.zeros((int(counts.sum()), 3))
    done = _decode_bulk(joined, firsts, counts, row0, xyz)
    _fill_slow(xyz, row0, counts, kinds, subs, done)
    is_polyline = np.array([k in _POLYLINE_TAG for k in kinds], dtype=bool)
    return xyz, counts, types, ids, is_polyline


def map_polylines(map_features) -> tuple[list[np.ndarray], np.ndarray, np.ndarray, np.ndarray]:
    """Raw map geometry per feature: float64 [n, 3] points each, type code, feature id, is-polyline flag."""
    xyz, counts, types, ids, is_polyline = map_geometry(map_features)
    return np.split(xyz, np.cumsum(counts)[:-1]), types, ids, is_polyline


def _rows24(a: np.ndarray) -> np.ndarray:
    """A C-contiguous float64 [n, 3] array as [n] 24-byte items (a view: row scatters then copy whole rows)."""
    return a.view(np.dtype((np.void, a.shape[1] * a.itemsize))).reshape(-1)


class _Layout:
    """Where `segment_map` puts each kept point: input row, flat (segment, slot) index, and the
    kept points that also end the previous segment."""

    def __init__(self, rows: np.ndarray, flat: np.ndarray, dup: np.ndarray, dup_flat: np.ndarray,
                 num_segments: int, seg_feat: np.ndarray) -> None:
        """rows [m] into the input points, flat [m] into [M * P], dup [d] into rows, dup_flat [d], M, seg_feat [M]."""
        self.rows, self.flat, self.dup, self.dup_flat = rows, flat, dup, dup_flat
        self.num_segments, self.seg_feat = num_segments, seg_feat

    def scatter(self, values: np.ndarray, points_per_segment: int) -> np.ndarray:
        """Per kept point values [m, k] (float64, C-contiguous) -> [M, P, k] (zeros where no point)."""
        k = values.shape[1]
        out = np.zeros((self.num_segments, points_per_segment, k))
        rows = _rows24(out.reshape(-1, k))
        rows[self.flat] = _rows24(values)
        rows[self.dup_flat] = _rows24(np.take(values, self.dup, axis=0))
        return out

    def valid(self, points_per_segment: int) -> np.ndarray:
        """[M, P] bool: where a point is."""
        valid = np.zeros(self.num_segments * points_per_segment, dtype=bool)
        valid[self.flat] = True
        valid[self.dup_flat] = True
        return valid.reshape(self.num_segments, points_per_segment)


def _layout(
    x: np.ndarray, y: np.ndarray, lens: np.ndarray, types: np.ndarray, is_polyline: np.ndarray,
    spacing_m: float, gap_m: float, P: int,
) -> _Layout:
    """The segmentation of `segment_map` (its docstring and the module's) as indices only."""
    if native.library() is not None:  # the same indices in one pass (data_prep.native)
        return _Layout(*native.map_segments(x, y, lens, types, is_polyline, spacing_m, gap_m, P))
    lens = np.asarray(lens, dtype=np.int64)
    # distance from the previous point, for the input order (the first point of a feature gets a
    # step too; it starts a piece, so its step is zeroed before use)
    step = np.empty(len(x))
    step[:1] = 0.0
    np.hypot(x[1:] - x[:-1], y[1:] - y[:-1], out=step[1:])
    src = None  # input row of each point once polygons are closed (None: the identity)
    # close polygons: repeat each polygon's first point after its last
    closing = ~is_polyline & (lens > 2)
    if closing.any():
        ends = np.cumsum(lens)
        last_row, first_row = ends[closing] - 1, (ends - lens)[closing]
        src = np.insert(np.arange(len(x)), ends[closing], first_row)
        step = np.insert(step, ends[closing], np.hypot(x[first_row] - x[last_row], y[first_row] - y[last_row]))
        lens = lens + closing
    keep_feat = (lens > 0) & (types >= 0)
    if not keep_feat.all():
        keep_point = np.repeat(keep_feat, lens)
        src = np.compress(keep_point, np.arange(len(x)) if src is None else src)
        step = np.compress(keep_point, step)
        lens = np.where(keep_feat, lens, 0)
    n = len(step)
    if n == 0:
        z = np.zeros(0, dtype=np.int64)
        return _Layout(z, z, z, z, 0, z)
    ends = np.cumsum(lens)
    first_of_feat = np.zeros(n, dtype=bool)
    first_of_feat[(ends - lens)[lens > 0]] = True
    poly = np.repeat(is_polyline, lens)
    start = first_of_feat | (poly & (step > gap_m))
    step[start] = 0.0
    # arc length inside each piece (cumsum over all points, as the docstring's rule is defined)
    cum = np.cumsum(step)
    start_idx = np.flatnonzero(start)
    piece_len = np.diff(np.append(start_idx, n))
    arc = cum - np.repeat(cum[start_idx], piece_len)
    last = np.ones(n, dtype=bool)
    last[:-1] = start[1:]
    bins = np.floor(arc / spacing_m)
    new_bin = np.ones(n, dtype=bool)
    np.not_equal(bins[1:], bins[:-1], out=new_bin[1:])
    kept = np.flatnonzero(~poly | start | last | new_bin)
    # rank of each kept point inside its piece (every piece's first point is kept)
    m = len(kept)
    first_idx = np.flatnonzero(start[kept])
    plen = np.diff(np.append(first_idx, m))
    rank = np.arange(m) - np.repeat(first_idx, plen)
    stride = P - 1
    nseg = np.maximum(1, -(-(plen - 1) // stride))
    seg_base = np.cumsum(nseg) - nseg
    seg, slot = np.divmod(rank, stride)
    is_last = rank == np.repeat(plen, plen) - 1
    on_edge = (rank > 0) & (slot == 0)
    end_here = is_last & on_edge  # the piece's last point closes the previous segment instead
    seg[end_here] -= 1
    slot[end_here] = stride
    flat = (np.repeat(seg_base, plen) + seg) * P + slot  # flat (segment, slot) index: one-axis scatters are faster
    dup = np.flatnonzero(on_edge & ~is_last)  # also the last point of the previous segment
    dup_flat = flat[dup] - P + stride
    feat_of_piece = np.searchsorted(ends, kept[first_idx], side="right")  # feature row of each piece
    rows = kept if src is None else src[kept]
    return _Layout(rows, flat, dup, dup_flat, int(nseg.sum()), np.repeat(feat_of_piece, nseg))


def segment_map(
    points: list[np.ndarray] | tuple[np.ndarray, np.ndarray],
    types: np.ndarray,
    ids: np.ndarray,
    is_polyline: np.ndarray,
    spacing_m: float = 1.0,
    gap_m: float = 5.0,
    points_per_segment: int = POINTS_PER_SEGMENT,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cut features into segments: (points [M, P, 3] float64, valid [M, P], feature row [M]).

    `points` is a list of per-feature arrays, or (concatenated points, points per feature).
    """
    P = points_per_segment
    if isinstance(points, tuple):
        xyz, lens = points
    else:
        lens = np.array([len(p) for p in points], dtype=np.int64)
        xyz = np.concatenate(points) if len(points) else np.zeros((0, 3))
    xyz = np.ascontiguousarray(xyz, dtype=np.float64).reshape(-1, 3)
    lay = _layout(xyz[:, 0], xyz[:, 1], lens, types, is_polyline, spacing_m, gap_m, P)
    return lay.scatter(np.take(xyz, lay.rows, axis=0), P), lay.valid(P), lay.seg_feat


# ---------------------------------------------------------------- scene


def _check_scenario(scenario: scenario_pb2.Scenario, split: str) -> int:
    """Steps per track; ValueError for an unknown split, SceneError for a scenario of the wrong shape."""
    tracks = scenario.tracks
    return _check_shape(scenario, split, [t.id for t in tracks], [len(t.states) for t in tracks])


def _check_shape(scenario: scenario_pb2.Scenario, split: str, track_ids: list, num_states: list) -> int:
    """`_check_scenario` on tracks given by their ids and states counts (the scenario's tracks may be absent)."""
    sid = scenario.scenario_id
    if split not in ("train", "val", "test"):
        raise ValueError(f"split must be train, val or test, got {split!r}")
    cur = scenario.current_time_index
    if cur != CURRENT_INDEX:
        raise SceneError(f"scenario {sid!r}: current_time_index {cur}, expected {CURRENT_INDEX}")
    if not len(num_states):
        raise SceneError(f"scenario {sid!r}: no tracks")
    num_steps = num_states[0]
    need = HISTORY_STEPS if split == "test" else NUM_STEPS
    for i, (tid, n) in enumerate(zip(track_ids, num_states, strict=True)):
        if n != num_steps or num_steps < need:
            raise SceneError(
                f"scenario {sid!r}: track {i} (id {tid}) has {n} states; every track needs "
                f"the same number, at least {need} for the {split} split"
            )
    return num_steps


def _decode_states(
    scenario: scenario_pb2.Scenario, num_steps: int, raw: bytes | None
) -> tuple[np.ndarray, bytes | None, list | None]:
    """Global track states [T, S, 10], and the raw bytes and map features' byte ranges (None: use the messages)."""
    sections = scenario_ranges(raw, scenario) if raw is not None else None
    if sections is None:
        raw = None
    states = track_states(scenario.tracks, num_steps, raw, sections[0] if sections else None)
    return states, raw, (sections[1] if sections else None)


class _SceneFrame:
    """The scene frame: origin (x0, y0), x along heading h0 (module docstring)."""

    def __init__(self, x0: np.float64, y0: np.float64, h0: float) -> None:
        """Frame at global position (x0, y0) and heading h0."""
        self.x0, self.y0, self.h0 = x0, y0, h0
        self.c, self.s = np.cos(h0), np.sin(h0)

    def rotate(self, v: np.ndarray) -> np.ndarray:
        """R(-h0) v over the last axis (explicit: matmul on stacked 2-vectors is slow)."""
        out = np.empty(v.shape)
        out[..., 0] = self.c * v[..., 0] + self.s * v[..., 1]
        out[..., 1] = self.c * v[..., 1] - self.s * v[..., 0]
        return out

    def xy(self, xy: np.ndarray) -> np.ndarray:
        """Global x, y -> scene-frame x, y (float64)."""
        return self.rotate(xy - np.array([self.x0, self.y0]))

    def states(self, st: np.ndarray) -> np.ndarray:
        """[..., 10] global -> [..., 9] scene-frame x, y, z, l, w, h, heading, vx, vy (invalid: 0)."""
        out = np.empty(st.shape[:-1] + (9,))
        out[..., 0:2] = self.xy(st[..., 0:2])
        out[..., 2:6] = st[..., 2:6]
        out[..., 6] = _wrap(st[..., 6] - self.h0)
        out[..., 7:9] = self.rotate(st[..., 7:9])
        out[st[..., 9] <= 0.5] = 0.0
        return out


def _sdc_frame(scenario: scenario_pb2.Scenario, states: np.ndarray, valid_all: np.ndarray) -> _SceneFrame:
    """The frame of the SDC's current state (SceneError when the SDC is not a track valid now)."""
    sdc, cur = scenario.sdc_track_index, scenario.current_time_index
    if not 0 <= sdc < len(states) or not valid_all[sdc, cur]:
        raise SceneError(f"scenario {scenario.scenario_id!r}: sdc_track_index {sdc} is not a track valid at step {cur}")
    return _SceneFrame(states[sdc, cur, 0], states[sdc, cur, 1], float(states[sdc, cur, 6]))


def _select_tracks(scenario: scenario_pb2.Scenario, valid_all: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Targets' track indices, the kept tracks (valid in the history, or a target), each track's kept row (-1: dropped)."""
    sid, n_tracks = scenario.scenario_id, len(valid_all)
    track_index = np.array([p.track_index for p in scenario.tracks_to_predict], dtype=np.int64)
    if len(track_index) and (track_index.min() < 0 or track_index.max() >= n_tracks):
        raise SceneError(f"scenario {sid!r}: tracks_to_predict index out of range ({track_index.tolist()})")
    if len(np.unique(track_index)) != len(track_index):
        raise SceneError(f"scenario {sid!r}: tracks_to_predict repeats a track ({track_index.tolist()})")
    kept_mask = valid_all[:, :HISTORY_STEPS].any(axis=1)
    kept_mask[track_index] = True
    kept = np.nonzero(kept_mask)[0]
    row_of = np.full(n_tracks, -1, dtype=np.int64)
    row_of[kept] = np.arange(len(kept))
    return track_index, kept, row_of


def _fixed_xy(xy: np.ndarray, sid: str, field: str) -> np.ndarray:
    """float64 scene-frame x, y -> int32 micrometres (SceneError when out of range)."""
    try:
        return shards.quantize_xy(xy, f"scenario {sid!r} field {field!r}")
    except shards.ShardError as exc:
        raise SceneError(str(exc)) from exc


def _history(
    frame: _SceneFrame, states: np.ndarray, valid_all: np.ndarray, kept: np.ndarray, sid: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Kept tracks' history [A, 11]: float64 scene-frame states, float32 states, valid, x, y micrometres."""
    hist = frame.states(states[kept, :HISTORY_STEPS])  # [A, 11, 9]
    hist_valid = valid_all[kept, :HISTORY_STEPS]
    hist_um = _fixed_xy(hist[..., :2], sid, "history")  # [A, 11, 2]
    history = hist.astype(np.float32)
    history[..., :2] = shards.xy_to_float32(hist_um)
    return hist, history, hist_valid, hist_um


def _futures(
    frame: _SceneFrame, states: np.ndarray, valid_all: np.ndarray, kept: np.ndarray, track_index: np.ndarray,
    split: str, sid: str,
) -> dict[str, np.ndarray]:
    """Targets' future and kept tracks' 2 Hz boxes by scene-record key (zeros, invalid for the test split)."""
    cur, n_t = CURRENT_INDEX, len(track_index)
    future = np.zeros((n_t, FUTURE_STEPS, 5), dtype=np.float32)
    future_um = np.zeros((n_t, FUTURE_STEPS, 2), dtype=np.int32)
    future_valid = np.zeros((n_t, FUTURE_STEPS), dtype=bool)
    box = np.zeros((len(kept), len(BOX_STEPS), 5), dtype=np.float32)
    box_um = np.zeros((len(kept), len(BOX_STEPS), 2), dtype=np.int32)
    box_valid = np.zeros((len(kept), len(BOX_STEPS)), dtype=bool)
    if split != "test":
        fut = frame.states(states[track_index, cur + 1 : cur + 1 + FUTURE_STEPS])
        future_um[:] = _fixed_xy(fut[..., :2], sid, "future")
        future[:] = fut[..., [0, 1, 6, 7, 8]]
        future[..., :2] = shards.xy_to_float32(future_um)
        future_valid[:] = valid_all[track_index, cur + 1 : cur + 1 + FUTURE_STEPS]
        bx = frame.states(states[kept[:, None], BOX_STEPS])
        box_um[:] = _fixed_xy(bx[..., :2], sid, "box_future")
        box[:] = bx[..., [0, 1, 3, 4, 6]]
        box[..., :2] = shards.xy_to_float32(box_um)
        box_valid[:] = valid_all[kept[:, None], BOX_STEPS]
    return {"future": future, "future_valid": future_valid, "box_future": box, "box_future_valid": box_valid,
            "future_xy_um": future_um, "box_future_xy_um": box_um}


def _target_anchors(hist: np.ndarray, hist_valid: np.ndarray, target_rows: np.ndarray) -> np.ndarray:
    """Targets' current scene-frame x, y (the last valid history step when invalid now); the SDC's without targets."""
    n_t = len(target_rows)
    if not n_t:
        return np.zeros((1, 2))  # no targets: nearest to the SDC
    th = hist[target_rows]
    tv = hist_valid[target_rows]
    last = HISTORY_STEPS - 1 - np.argmax(tv[:, ::-1], axis=1)
    return th[np.arange(n_t), last, :2]


def _nearest_segments(seg_xy: np.ndarray, seg_valid: np.ndarray, anchors: np.ndarray, limit: int) -> np.ndarray:
    """Indices, in order, of the `limit` segments whose closest valid point is nearest to an anchor."""
    d = np.linalg.norm(seg_xy[:, :, None, :] - anchors[None, None], axis=-1).min(axis=2)  # [M, P]
    d = np.where(seg_valid, d, np.inf).min(axis=1)
    return np.sort(np.argpartition(d, limit - 1)[:limit])


def _map_segments(
    geometry: tuple, frame: _SceneFrame, spacing_m: float, gap_m: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """All map segments of `map_geometry`'s arrays: z [M, P] (invalid: 0), valid, feature row,
    scene-frame x, y [M, P, 2] (invalid: 0); feature types, ids."""
    xyz, counts, types, ids, is_poly = geometry
    xyz = np.ascontiguousarray(xyz, dtype=np.float64).reshape(-1, 3)
    lay = _layout(xyz[:, 0], xyz[:, 1], counts, types, is_poly, spacing_m, gap_m, POINTS_PER_SEGMENT)
    # the kept points only, rotated before the scatter (frame.xy's arithmetic, on contiguous columns)
    dx = np.take(xyz[:, 0], lay.rows) - frame.x0
    dy = np.take(xyz[:, 1], lay.rows) - frame.y0
    kept_xy = np.empty((len(lay.rows), 2))
    np.add(frame.c * dx, frame.s * dy, out=kept_xy[:, 0])
    np.subtract(frame.c * dy, frame.s * dx, out=kept_xy[:, 1])
    seg_xy = lay.scatter(kept_xy, POINTS_PER_SEGMENT)
    seg_z = lay.scatter(np.take(xyz[:, 2], lay.rows)[:, None], POINTS_PER_SEGMENT)[..., 0]
    return seg_z, lay.valid(POINTS_PER_SEGMENT), lay.seg_feat, seg_xy, types, ids


def _map_points(seg_z: np.ndarray, seg_valid: np.ndarray, seg_xy: np.ndarray, sid: str) -> tuple[np.ndarray, np.ndarray]:
    """Kept segments' float32 scene-frame points [M, P, 3] and their x, y micrometres."""
    map_um = _fixed_xy(seg_xy, sid, "map_points")
    map_points = np.zeros(seg_z.shape + (3,), dtype=np.float32)
    map_points[..., :2] = shards.xy_to_float32(map_um)
    map_points[..., 2] = np.where(seg_valid, seg_z, 0.0)
    return map_points, map_um


def _traffic_lights(scenario: scenario_pb2.Scenario, ids: np.ndarray, types: np.ndarray, seg_feat: np.ndarray) -> np.ndarray:
    """Traffic-light state per segment at the current step, from its lane id (0: none or not a lane)."""
    cur = scenario.current_time_index
    tl = np.zeros(len(seg_feat), dtype=np.int8)
    if len(scenario.dynamic_map_states) > cur:
        lane_states = scenario.dynamic_map_states[cur].lane_states
        if len(lane_states):
            lanes = np.array([ls.lane for ls in lane_states], dtype=np.int64)
            states = np.array([ls.state for ls in lane_states], dtype=np.int8)
            # a lane listed twice takes its last state; features look their id up among the lanes sorted
            order = np.argsort(lanes, kind="stable")
            lanes, states = lanes[order], states[order]
            last = np.append(lanes[1:] != lanes[:-1], True)
            lanes, states = lanes[last], states[last]
            at = np.minimum(np.searchsorted(lanes, ids), len(lanes) - 1)
            feat_tl = np.where(lanes[at] == ids, states[at], 0).astype(np.int8)
            is_lane = types[seg_feat] <= 3
            tl = np.where(is_lane, feat_tl[seg_feat], 0).astype(np.int8)
    return tl


def extract_scene(
    scenario: scenario_pb2.Scenario,
    split: str,
    max_map_segments: int = 1024,
    spacing_m: float = 1.0,
    gap_m: float = 5.0,
    raw: bytes | None = None,
) -> dict:
    """Scene record of one Scenario (contracts section 2, with the `*_xy_um` extra keys);
    `split` 'test' has no future.

    `raw`, the bytes the scenario was parsed from, lets the bulk arrays be decoded from them
    directly (faster; the result is the same)."""
    num_steps = _check_scenario(scenario, split)
    tracks = scenario.tracks
    states, raw, map_ranges = _decode_states(scenario, num_steps, raw)
    track_ids = np.array([t.id for t in tracks], dtype=np.int64)
    object_types = np.array([t.object_type for t in tracks], dtype=np.int8)
    geometry = map_geometry(scenario.map_features, raw, map_ranges)
    return _scene(scenario, split, states, track_ids, object_types, geometry, max_map_segments, spacing_m, gap_m)


def extract_wire_scene(
    decoded: WireScenario,
    split: str,
    max_map_segments: int = 1024,
    spacing_m: float = 1.0,
    gap_m: float = 5.0,
) -> dict:
    """`extract_scene` of a scenario decoded by `wire_scenario.decode_scenario` (the same record)."""
    light, states = decoded.light, decoded.states
    _check_shape(light, split, decoded.track_ids.tolist(), [states.shape[1]] * len(states))
    geometry = (decoded.map_xyz, decoded.map_counts, decoded.map_types, decoded.map_ids, decoded.map_is_polyline)
    return _scene(light, split, states, decoded.track_ids, decoded.object_types.astype(np.int8), geometry,
                  max_map_segments, spacing_m, gap_m)


def scene_from_bytes(
    raw: bytes, split: str, max_map_segments: int = 1024, spacing_m: float = 1.0, gap_m: float = 5.0
) -> dict:
    """`extract_scene` of the Scenario serialized in `raw`, without building its tracks and map as messages
    where the bytes allow (`wire_scenario`); DecodeError when they are not a Scenario."""
    decoded = decode_scenario(raw)
    if decoded is None:
        return extract_scene(scenario_pb2.Scenario.FromString(raw), split, max_map_segments, spacing_m, gap_m, raw)
    return extract_wire_scene(decoded, split, max_map_segments, spacing_m, gap_m)


def _scene(
    scenario: scenario_pb2.Scenario, split: str, states: np.ndarray, track_ids: np.ndarray, object_types: np.ndarray,
    geometry: tuple, max_map_segments: int, spacing_m: float, gap_m: float,
) -> dict:
    """The scene record from global track states [T, S, 10] and map geometry (`map_geometry`'s five arrays);
    `scenario` gives the other fields (its tracks and map features are not read)."""
    sid = scenario.scenario_id
    valid_all = states[..., 9] > 0.5
    frame = _sdc_frame(scenario, states, valid_all)
    track_index, kept, row_of = _select_tracks(scenario, valid_all)
    hist, history, hist_valid, hist_um = _history(frame, states, valid_all, kept, sid)
    fut = _futures(frame, states, valid_all, kept, track_index, split, sid)
    seg_z, seg_valid, seg_feat, seg_xy, types, ids = _map_segments(geometry, frame, spacing_m, gap_m)
    if len(seg_feat) > max_map_segments:
        anchors = _target_anchors(hist, hist_valid, row_of[track_index])
        sel = _nearest_segments(seg_xy, seg_valid, anchors, max_map_segments)
        seg_z, seg_valid, seg_feat, seg_xy = seg_z[sel], seg_valid[sel], seg_feat[sel], seg_xy[sel]
    map_points, map_um = _map_points(seg_z, seg_valid, seg_xy, sid)
    interest = set(scenario.objects_of_interest)
    scene = {
        "scenario_id": sid,
        "origin": np.array([frame.x0, frame.y0, frame.h0], dtype=np.float64),
        "track_ids": track_ids[kept],
        "object_types": object_types[kept],
        "is_sdc": kept == scenario.sdc_track_index,
        "is_interest": np.array([int(track_ids[k]) in interest for k in kept], dtype=bool),
        "history": history,
        "history_valid": hist_valid,
        "target_index": row_of[track_index],
        "target_difficulty": np.array([p.difficulty for p in scenario.tracks_to_predict], dtype=np.int8),
        "future": fut["future"],
        "future_valid": fut["future_valid"],
        "box_future": fut["box_future"],
        "box_future_valid": fut["box_future_valid"],
        "map_points": map_points,
        "map_point_valid": seg_valid,
        "map_types": types[seg_feat].astype(np.int8),
        "map_feature_ids": ids[seg_feat],
        "map_tl_state": _traffic_lights(scenario, ids, types, seg_feat),
        # int32 micrometres of the x, y above (module docstring); stored by data_prep.shards
        "history_xy_um": hist_um,
        "future_xy_um": fut["future_xy_um"],
        "box_future_xy_um": fut["box_future_xy_um"],
        "map_points_xy_um": map_um,
    }
    check_finite(scene)
    return scene


# Column names of the float arrays of a scene record (contracts section 2), for the error message.
FLOAT_COLUMNS = {
    "origin": ("x", "y", "heading"),
    "history": ("x", "y", "z", "length", "width", "height", "heading", "vx", "vy"),
    "future": ("x", "y", "heading", "vx", "vy"),
    "box_future": ("x", "y", "length", "width", "heading"),
    "map_points": ("x", "y", "z"),
}


def check_finite(scene: dict) -> None:
    """SceneError naming the scenario, field, row, step and column of the first NaN/inf of a scene record.

    Every numeric field is checked where a scenario enters the pipeline: a NaN heading or size
    would otherwise pass prep and make the loss NaN from the first step.
    """
    sid = scene.get("scenario_id")
    for name, value in scene.items():
        arr = np.asarray(value) if isinstance(value, np.ndarray) else None
        if arr is None or arr.dtype.kind != "f" or np.isfinite(arr).all():
            continue
        where = tuple(int(i) for i in np.argwhere(~np.isfinite(arr))[0])
        columns = FLOAT_COLUMNS.get(name)
        column = f" column {columns[where[-1]]!r}" if columns and where[-1] < len(columns) else ""
        if name in ("history", "box_future") and "track_ids" in scene:
            row = f" (track id {int(scene['track_ids'][where[0]])})"
        elif name == "future" and "track_ids" in scene and "target_index" in scene:
            row = f" (track id {int(scene['track_ids'][scene['target_index'][where[0]]])})"
        else:
            row = ""
        raise SceneError(
            f"scenario {sid!r}: field {name!r} has a non-finite value {float(arr[where])!r} at index "
            f"{list(where)}{row}{column}"
        )
