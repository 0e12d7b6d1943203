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

import numpy as np

from data_prep import shards, wire
from data_prep.proto import scenario_pb2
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


def map_geometry(
    map_features, raw: bytes | None = None, ranges=None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """All features' raw geometry, concatenated: float64 points [n, 3], points per feature [F],
    type code [F] (-1: no geometry), feature id [F], is-polyline flag [F].

    With `raw` (the serialized Scenario) and `ranges` (each MapFeature's byte range in it), points
    are decoded from those bytes; otherwise each feature is re-serialized first."""
    kinds, subs, bufs, firsts, counts = [], [], [], [], []
    sum_len = 0
    if raw is not None and (ranges is None or len(ranges) != len(map_features)):
        raw = None
    n_feat = len(map_features)
    types = np.zeros(n_feat, dtype=np.int64)
    ids = np.zeros(n_feat, dtype=np.int64)
    for i, feature in enumerate(map_features):
        kind = feature.WhichOneof("feature_data")
        ids[i] = feature.id
        sub = getattr(feature, kind) if kind else None
        if kind == "lane":
            types[i] = sub.type
            pts = sub.polyline
        elif kind == "road_line":
            types[i] = ROAD_LINE_BASE + sub.type
            pts = sub.polyline
        elif kind == "road_edge":
            types[i] = ROAD_EDGE_BASE + sub.type
            pts = sub.polyline
        elif kind in _POLYGON_TYPES:
            types[i] = _POLYGON_TYPES[kind]
            pts = sub.polygon
        elif kind == "stop_sign":
            types[i] = STOP_SIGN
            pts = None
        else:
            types[i] = -1  # feature without geometry: dropped
            pts = None
        kinds.append(kind)
        subs.append(sub)
        if pts is not None and len(pts):
            tag = _POLYLINE_TAG.get(kind, _POLYGON_TAG)
            if raw is not None:
                sub_fields = wire.field_ranges(raw, *ranges[i])
                first = -1
                if sub_fields and sub_fields[0][0] == _FIELD_OF_KIND[kind]:
                    first = wire.skip_to_field(raw, tag, sub_fields[0][1], sub_fields[0][2])
                firsts.append(first)
            else:
                b = sub.SerializeToString()
                bufs.append(b)
                first = wire.skip_to_field(b, tag)
                firsts.append(first + sum_len if first >= 0 else -1)
                sum_len += len(b)
            counts.append(len(pts))
        else:
            firsts.append(-1)
            counts.append(1 if kind == "stop_sign" else 0)
    counts_a = np.array(counts, dtype=np.int64)
    firsts_a = np.array(firsts, dtype=np.int64)
    row0 = np.cumsum(counts_a) - counts_a
    xyz = np.zeros((int(counts_a.sum()), 3))
    done = np.zeros(n_feat, dtype=bool)
    sel = np.nonzero(firsts_a >= 0)[0]
    if len(sel):
        joined = raw if raw is not None else b"".join(bufs)
        u8 = np.frombuffer(joined, dtype=np.uint8)
        tags = u8[firsts_a[sel]]
        # lanes and polygons use different tags; the decoders check one tag, so group by it
        for tag in np.unique(tags):
            group = np.nonzero(tags == tag)[0]
            feats = sel[group]
            gfirst, gcount = firsts_a[feats], counts_a[feats]
            gv = wire.decode_uniform_points(joined, gfirst, gcount, int(tag))
            if gv is None:
                gb = wire.record_bounds(u8, gfirst, gcount, int(tag))
                gv = (
                    None if gb is None
                    else wire.decode_records(u8, gb[0], gb[1], wire.POINT_FIELDS, wire._POINT_TABLES)
                )
            if gv is None:
                continue  # that group falls back to the attribute path
            xyz[_ranges(row0[feats], gcount)] = gv
            done[feats] = True
    for i in np.nonzero(~done & (counts_a > 0))[0]:
        kind, sub = kinds[i], subs[i]
        if kind == "stop_sign":
            p = sub.position
            xyz[row0[i]] = (p.x, p.y, p.z)
        else:
            xyz[row0[i] : row0[i] + counts_a[i]] = _points_slow(
                sub.polygon if kind in _POLYGON_TYPES else sub.polyline)
    is_polyline = np.array([k in _POLYLINE_TAG for k in kinds], dtype=bool)
    return xyz, counts_a, types, ids, is_polyline


def map_polylines(map_features) -> tuple[list[np.ndarray], np.ndarray, np.ndarray, np.ndarray]:
    """Raw map geometry per feature: float64 [n, 3] points each, type code, feature id, is-polyline flag."""
    xyz, counts, types, ids, is_polyline = map_geometry(map_features)
    return np.split(xyz, np.cumsum(counts)[:-1]), types, ids, is_polyline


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
    lens = np.asarray(lens, dtype=np.int64)
    # close polygons: repeat each polygon's first point after its last
    closing = ~is_polyline & (lens > 2)
    if closing.any():
        # scatter instead of np.insert: each point moves by the closing points inserted before it
        shift = np.repeat(np.cumsum(closing) - closing, lens)
        new_lens = lens + closing
        closed = np.empty((len(xyz) + int(closing.sum()), 3))
        closed[np.arange(len(xyz)) + shift] = xyz
        closed[np.cumsum(new_lens)[closing] - 1] = xyz[(np.cumsum(lens) - lens)[closing]]
        xyz, lens = closed, new_lens
    keep_feat = (lens > 0) & (types >= 0)
    if not keep_feat.all():
        xyz = xyz[np.repeat(keep_feat, lens)]
        lens = np.where(keep_feat, lens, 0)
    if lens.sum() == 0:
        return np.zeros((0, P, 3)), np.zeros((0, P), dtype=bool), np.zeros(0, dtype=np.int64)
    feat = np.repeat(np.arange(len(lens)), lens)
    n = len(xyz)
    first_of_feat = np.ones(n, dtype=bool)
    first_of_feat[1:] = feat[1:] != feat[:-1]
    poly = is_polyline[feat]
    step = np.zeros(n)
    step[1:] = np.hypot(np.diff(xyz[:, 0]), np.diff(xyz[:, 1]))
    step[first_of_feat] = 0.0
    start = first_of_feat | (poly & (step > gap_m))
    step[start] = 0.0
    # arc length inside each piece
    cum = np.cumsum(step)
    piece = np.cumsum(start) - 1
    arc = cum - cum[np.nonzero(start)[0]][piece]
    last = np.ones(n, dtype=bool)
    last[:-1] = start[1:]
    bins = np.floor(arc / spacing_m)
    new_bin = np.ones(n, dtype=bool)
    new_bin[1:] = bins[1:] != bins[:-1]
    keep = ~poly | start | last | new_bin
    xyz, piece = xyz[keep], piece[keep]
    # rank of each kept point inside its piece
    m = len(xyz)
    pstart = np.ones(m, dtype=bool)
    pstart[1:] = piece[1:] != piece[:-1]
    first_idx = np.nonzero(pstart)[0]
    pid = np.cumsum(pstart) - 1
    rank = np.arange(m) - first_idx[pid]
    plen = np.diff(np.append(first_idx, m))
    stride = P - 1
    nseg = np.maximum(1, -(-(plen - 1) // stride))
    seg_base = np.concatenate([[0], np.cumsum(nseg)[:-1]])
    is_last = rank == plen[pid] - 1
    primary = ~(is_last & (rank > 0) & (rank % stride == 0))
    seg = np.where(primary, rank // stride, rank // stride - 1)
    slot = np.where(primary, rank % stride, stride)
    M = int(nseg.sum())
    out = np.zeros((M, P, 3))
    valid = np.zeros((M, P), dtype=bool)
    flat = (seg_base[pid] + seg) * P + slot  # flat (segment, slot) index: one-axis scatters are faster
    out_flat, valid_flat = out.reshape(-1, 3), valid.reshape(-1)
    out_flat[flat] = xyz
    valid_flat[flat] = True
    dup = (rank > 0) & (rank % stride == 0) & ~is_last  # also the last point of the previous segment
    dup_flat = flat[dup] - P + stride
    out_flat[dup_flat] = xyz[dup]
    valid_flat[dup_flat] = True
    feat_of_piece = feat[keep][first_idx]
    return out, valid, np.repeat(feat_of_piece, nseg)


# ---------------------------------------------------------------- scene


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
    sid = scenario.scenario_id
    if split not in ("train", "val", "test"):
        raise ValueError(f"split must be train, val or test, got {split!r}")
    cur = scenario.current_time_index
    if cur != CURRENT_INDEX:
        raise SceneError(f"scenario {sid!r}: current_time_index {cur}, expected {CURRENT_INDEX}")
    tracks = scenario.tracks
    if not len(tracks):
        raise SceneError(f"scenario {sid!r}: no tracks")
    num_steps = len(tracks[0].states)
    need = HISTORY_STEPS if split == "test" else NUM_STEPS
    for i, t in enumerate(tracks):
        if len(t.states) != num_steps or num_steps < need:
            raise SceneError(
                f"scenario {sid!r}: track {i} (id {t.id}) has {len(t.states)} states; every track needs "
                f"the same number, at least {need} for the {split} split"
            )
    sections = scenario_ranges(raw, scenario) if raw is not None else None
    if sections is None:
        raw = None
    states = track_states(tracks, num_steps, raw, sections[0] if sections else None)  # [T, S, 10] global
    valid_all = states[..., 9] > 0.5
    sdc = scenario.sdc_track_index
    if not 0 <= sdc < len(tracks) or not valid_all[sdc, cur]:
        raise SceneError(f"scenario {sid!r}: sdc_track_index {sdc} is not a track valid at step {cur}")
    x0, y0, h0 = states[sdc, cur, 0], states[sdc, cur, 1], float(states[sdc, cur, 6])
    c, s = np.cos(h0), np.sin(h0)

    def rotate(v: np.ndarray) -> np.ndarray:
        """R(-h0) v over the last axis (explicit: matmul on stacked 2-vectors is slow)."""
        out = np.empty(v.shape)
        out[..., 0] = c * v[..., 0] + s * v[..., 1]
        out[..., 1] = c * v[..., 1] - s * v[..., 0]
        return out

    def to_scene_xy(xy: np.ndarray) -> np.ndarray:
        return rotate(xy - np.array([x0, y0]))

    track_index = np.array([p.track_index for p in scenario.tracks_to_predict], dtype=np.int64)
    if len(track_index) and (track_index.min() < 0 or track_index.max() >= len(tracks)):
        raise SceneError(f"scenario {sid!r}: tracks_to_predict index out of range ({track_index.tolist()})")
    if len(np.unique(track_index)) != len(track_index):
        raise SceneError(f"scenario {sid!r}: tracks_to_predict repeats a track ({track_index.tolist()})")
    kept_mask = valid_all[:, :HISTORY_STEPS].any(axis=1)
    kept_mask[track_index] = True
    kept = np.nonzero(kept_mask)[0]
    row_of = np.full(len(tracks), -1, dtype=np.int64)
    row_of[kept] = np.arange(len(kept))
    track_ids = np.array([t.id for t in tracks], dtype=np.int64)
    obj_types = np.array([t.object_type for t in tracks], dtype=np.int8)

    def frame_states(st: np.ndarray) -> np.ndarray:
        """[..., 10] global -> [..., 9] scene-frame x, y, z, l, w, h, heading, vx, vy (invalid: 0)."""
        out = np.empty(st.shape[:-1] + (9,))
        out[..., 0:2] = to_scene_xy(st[..., 0:2])
        out[..., 2:6] = st[..., 2:6]
        out[..., 6] = _wrap(st[..., 6] - h0)
        out[..., 7:9] = rotate(st[..., 7:9])
        out[st[..., 9] <= 0.5] = 0.0
        return out

    def fixed_xy(xy: np.ndarray, field: str) -> np.ndarray:
        """float64 scene-frame x, y -> int32 micrometres (SceneError when out of range)."""
        try:
            return shards.quantize_xy(xy, f"scenario {sid!r} field {field!r}")
        except shards.ShardError as exc:
            raise SceneError(str(exc)) from exc

    hist = frame_states(states[kept, :HISTORY_STEPS])  # [A, 11, 9]
    hist_valid = valid_all[kept, :HISTORY_STEPS]
    hist_um = fixed_xy(hist[..., :2], "history")  # [A, 11, 2]
    history = hist.astype(np.float32)
    history[..., :2] = shards.xy_to_float32(hist_um)
    n_t = len(track_index)
    future = np.zeros((n_t, FUTURE_STEPS, 5), dtype=np.float32)
    future_um = np.zeros((n_t, FUTURE_STEPS, 2), dtype=np.int32)
    future_valid = np.zeros((n_t, FUTURE_STEPS), dtype=bool)
    box = np.zeros((len(kept), len(BOX_STEPS), 5), dtype=np.float32)
    box_um = np.zeros((len(kept), len(BOX_STEPS), 2), dtype=np.int32)
    box_valid = np.zeros((len(kept), len(BOX_STEPS)), dtype=bool)
    if split != "test":
        fut = frame_states(states[track_index, cur + 1 : cur + 1 + FUTURE_STEPS])
        future_um[:] = fixed_xy(fut[..., :2], "future")
        future[:] = fut[..., [0, 1, 6, 7, 8]]
        future[..., :2] = shards.xy_to_float32(future_um)
        future_valid[:] = valid_all[track_index, cur + 1 : cur + 1 + FUTURE_STEPS]
        bx = frame_states(states[kept][:, BOX_STEPS])
        box_um[:] = fixed_xy(bx[..., :2], "box_future")
        box[:] = bx[..., [0, 1, 3, 4, 6]]
        box[..., :2] = shards.xy_to_float32(box_um)
        box_valid[:] = valid_all[kept][:, BOX_STEPS]

    # map
    xyz, counts, types, ids, is_poly = map_geometry(scenario.map_features, raw, sections[1] if sections else None)
    seg_pts, seg_valid, seg_feat = segment_map((xyz, counts), types, ids, is_poly, spacing_m, gap_m)
    seg_xy = to_scene_xy(seg_pts[..., :2])
    seg_xy[~seg_valid] = 0.0
    if len(seg_feat) > max_map_segments:
        if n_t:
            th = hist[row_of[track_index]]
            tv = hist_valid[row_of[track_index]]
            # current position, or the last valid history step when invalid now
            last = HISTORY_STEPS - 1 - np.argmax(tv[:, ::-1], axis=1)
            anchors = th[np.arange(n_t), last, :2]
        else:
            anchors = np.zeros((1, 2))  # no targets: nearest to the SDC
        d = np.linalg.norm(seg_xy[:, :, None, :] - anchors[None, None], axis=-1).min(axis=2)  # [M, P]
        d = np.where(seg_valid, d, np.inf).min(axis=1)
        sel = np.sort(np.argpartition(d, max_map_segments - 1)[:max_map_segments])
        seg_pts, seg_valid, seg_feat, seg_xy = seg_pts[sel], seg_valid[sel], seg_feat[sel], seg_xy[sel]
    map_um = fixed_xy(seg_xy, "map_points")
    map_points = np.zeros(seg_pts.shape, dtype=np.float32)
    map_points[..., :2] = shards.xy_to_float32(map_um)
    map_points[..., 2] = np.where(seg_valid, seg_pts[..., 2], 0.0)

    # traffic lights at the current step, per lane id
    tl = np.zeros(len(seg_feat), dtype=np.int8)
    if len(scenario.dynamic_map_states) > cur:
        lane_state = {ls.lane: ls.state for ls in scenario.dynamic_map_states[cur].lane_states}
        if lane_state:
            feat_tl = np.array([lane_state.get(int(i), 0) for i in ids], dtype=np.int8)
            is_lane = types[seg_feat] <= 3
            tl = np.where(is_lane, feat_tl[seg_feat], 0).astype(np.int8)

    interest = set(scenario.objects_of_interest)
    scene = {
        "scenario_id": sid,
        "origin": np.array([x0, y0, h0], dtype=np.float64),
        "track_ids": track_ids[kept],
        "object_types": obj_types[kept],
        "is_sdc": kept == sdc,
        "is_interest": np.array([int(track_ids[k]) in interest for k in kept], dtype=bool),
        "history": history,
        "history_valid": hist_valid,
        "target_index": row_of[track_index],
        "target_difficulty": np.array([p.difficulty for p in scenario.tracks_to_predict], dtype=np.int8),
        "future": future,
        "future_valid": future_valid,
        "box_future": box,
        "box_future_valid": box_valid,
        "map_points": map_points,
        "map_point_valid": seg_valid,
        "map_types": types[seg_feat].astype(np.int8),
        "map_feature_ids": ids[seg_feat],
        "map_tl_state": tl,
        # int32 micrometres of the x, y above (module docstring); stored by data_prep.shards
        "history_xy_um": hist_um,
        "future_xy_um": future_um,
        "box_future_xy_um": box_um,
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
