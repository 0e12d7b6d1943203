"""Synthetic WOMD scenes: determinism, well-formedness, kinematics, multimodality, prep round trip."""

from __future__ import annotations

import collections

import numpy as np
import pytest
import torch

from data_prep.proto import scenario_pb2
from data_prep.synth.generate import CURRENT_INDEX, NUM_STEPS, generate_batch, shard_paths, write_synth
from data_prep.tfrecord import iter_records

VEHICLE, PEDESTRIAN, CYCLIST = 1, 2, 3


def _states(track) -> np.ndarray:
    """[91, 10]: x, y, z, length, width, height, heading, vx, vy, valid."""
    return np.array([[s.center_x, s.center_y, s.center_z, s.length, s.width, s.height, s.heading, s.velocity_x,
                      s.velocity_y, s.valid] for s in track.states])


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


@pytest.fixture(scope="module")
def dataset():
    """96 scenes of seed 7 with the generator's ground truth: [(Scenario, SceneInfo)]."""
    out = []
    for start in (0, 32, 64):
        for payload, info in generate_batch(7, list(range(start, start + 32))):
            out.append((scenario_pb2.Scenario.FromString(payload), info, payload))
    return out


def test_same_seed_same_bytes_and_sharding_invariant(tmp_path):
    a = write_synth(tmp_path / "a", 5, seed=11, shards=2)
    b = write_synth(tmp_path / "b", 5, seed=11, shards=2)
    c = write_synth(tmp_path / "c", 5, seed=12, shards=2)
    one = write_synth(tmp_path / "one", 5, seed=11, shards=1)
    parallel = write_synth(tmp_path / "par", 5, seed=11, shards=2, workers=2)
    assert [p.read_bytes() for p in parallel] == [p.read_bytes() for p in a]
    assert [p.name for p in a] == ["synth-00000-of-00002.tfrecord", "synth-00001-of-00002.tfrecord"]
    assert a == shard_paths(tmp_path / "a", 2)
    assert [p.read_bytes() for p in a] == [p.read_bytes() for p in b]
    assert [p.read_bytes() for p in a] != [p.read_bytes() for p in c]
    split = [r.data for p in a for r in iter_records(p)]
    whole = [r.data for r in iter_records(one[0])]
    assert split == whole and len(whole) == 5
    assert not list((tmp_path / "a").glob("*.tmp")) and not list((tmp_path / "a").glob(".*"))


def test_bytes_are_canonical_protobuf(dataset):
    # our hand-laid wire format is exactly what the protobuf runtime would write
    for scenario, _, payload in dataset[:8]:
        assert scenario.SerializeToString() == payload


def test_scenarios_well_formed(dataset):
    target_types = collections.Counter()
    any_interest = any_late = any_signal = any_stop = 0
    for scenario, info, _ in dataset:
        assert list(scenario.timestamps_seconds) == pytest.approx(np.arange(NUM_STEPS) / 10.0)
        assert scenario.current_time_index == CURRENT_INDEX
        assert len(scenario.scenario_id) == 16
        ids = [t.id for t in scenario.tracks]
        assert len(set(ids)) == len(ids) and len(info.tracks) == len(ids)
        for t in scenario.tracks:
            assert len(t.states) == NUM_STEPS and t.object_type in (VEHICLE, PEDESTRIAN, CYCLIST)
            v = np.array([s.valid for s in t.states])
            assert v.any()
            any_late |= bool(not v.all())
        sdc = scenario.tracks[scenario.sdc_track_index]
        assert sdc.object_type == VEHICLE and all(s.valid for s in sdc.states)
        ttp = [r.track_index for r in scenario.tracks_to_predict]
        assert 1 <= len(ttp) <= 8 and len(set(ttp)) == len(ttp)
        for r in scenario.tracks_to_predict:
            st = _states(scenario.tracks[r.track_index])
            assert st[CURRENT_INDEX, 9] == 1 and st[CURRENT_INDEX + 1:, 9].sum() >= 40
            assert r.difficulty in (1, 2)
            target_types[scenario.tracks[r.track_index].object_type] += 1
        assert set(scenario.objects_of_interest) <= set(ids)
        any_interest |= len(scenario.objects_of_interest) > 0

        kinds = collections.Counter(f.WhichOneof("feature_data") for f in scenario.map_features)
        fids = [f.id for f in scenario.map_features]
        assert len(set(fids)) == len(fids)
        assert kinds["lane"] >= 12 and kinds["road_line"] >= 3 and kinds["road_edge"] >= 3
        lanes = {f.id: f.lane for f in scenario.map_features if f.HasField("lane")}
        for lane in lanes.values():
            assert set(lane.entry_lanes) <= set(lanes) and set(lane.exit_lanes) <= set(lanes)
            p = np.array([[q.x, q.y] for q in lane.polyline])
            step = np.linalg.norm(np.diff(p, axis=0), axis=1)
            assert np.all(np.abs(step[:-1] - 0.5) < 2e-3) and 0.1 < step[-1] <= 0.625 + 1e-9
        line_types = {f.road_line.type for f in scenario.map_features if f.HasField("road_line")}
        assert 7 in line_types  # solid double yellow centre line
        for f in scenario.map_features:
            if f.HasField("stop_sign"):
                any_stop = 1
                assert f.stop_sign.lane and set(f.stop_sign.lane) <= set(lanes)
            if f.HasField("crosswalk"):
                assert len(f.crosswalk.polygon) == 4
        assert len(scenario.dynamic_map_states) == NUM_STEPS
        if info.control == "signal":
            any_signal = 1
            states = np.array([[ls.state for ls in d.lane_states] for d in scenario.dynamic_map_states])
            assert states.shape[1] > 0 and set(np.unique(states)) <= {4, 5, 6}
            assert {ls.lane for ls in scenario.dynamic_map_states[0].lane_states} <= set(lanes)
        else:
            assert all(len(d.lane_states) == 0 for d in scenario.dynamic_map_states)
    assert target_types[VEHICLE] > 0 and target_types[PEDESTRIAN] >= 10 and target_types[CYCLIST] >= 10
    assert any_interest and any_late and any_signal and any_stop
    layouts = collections.Counter(info.layout for _, info, _ in dataset)
    assert layouts["4way"] > 10 and layouts["T"] > 10


def test_signal_phases_cycle(dataset):
    # over 9 s some signalised scene shows a road going green -> yellow -> red
    seen = set()
    for scenario, info, _ in dataset:
        if info.control != "signal":
            continue
        lane = scenario.dynamic_map_states[0].lane_states[0].lane
        seq = [next(ls.state for ls in d.lane_states if ls.lane == lane) for d in scenario.dynamic_map_states]
        changes = [(a, b) for a, b in zip(seq[:-1], seq[1:], strict=True) if a != b]
        seen.update(changes)
    assert {(6, 5), (5, 4), (4, 6)} <= seen


def test_kinematics(dataset):
    speed_err, lane_dist = [], []
    for scenario, info, _ in dataset:
        lanes = np.concatenate([[[q.x, q.y] for q in f.lane.polyline] for f in scenario.map_features
                                if f.HasField("lane")])
        for k, t in enumerate(scenario.tracks):
            st = _states(t)
            v = st[:, 9] > 0
            both = v[1:] & v[:-1]
            if both.any():
                moved = np.diff(st[:, :2], axis=0) / 0.1  # [90, 2] finite-difference velocity
                reported = 0.5 * (st[1:, 7:9] + st[:-1, 7:9])
                speed_err.append(np.linalg.norm(moved - reported, axis=1)[both].max())
                assert np.linalg.norm(moved, axis=1)[both].max() < 25.0  # no teleporting
            size = st[v][0, 3:6]
            lo, hi = {VEHICLE: ([3.5, 1.6, 1.2], [13, 2.7, 3.6]), PEDESTRIAN: ([0.3, 0.3, 1.2], [1, 1, 2.1]),
                      CYCLIST: ([1.4, 0.5, 1.3], [2.2, 1.0, 2.1])}[t.object_type]
            assert np.all(size >= lo) and np.all(size <= hi)
            if t.object_type == VEHICLE:
                sp = np.linalg.norm(st[:, 7:9], axis=1)
                fast = v & (sp > 3.0)
                course = np.arctan2(st[:, 8], st[:, 7])
                assert np.all(np.abs(_wrap(course - st[:, 6]))[fast] < 0.35)  # heading follows the motion
                # parked cars sit beside the road; the SDC stays valid after leaving the map
                if k != scenario.sdc_track_index and info.tracks[k].kind == "vehicle":
                    d = torch.cdist(torch.from_numpy(st[v, :2]), torch.from_numpy(lanes)).min(dim=1).values
                    lane_dist.append(float(d.max()))
    assert np.percentile(speed_err, 99) < 0.7 and max(speed_err) < 1.5
    assert np.percentile(lane_dist, 95) < 1.0 and max(lane_dist) < 3.0


def _in_rectangle(p: np.ndarray, rect: np.ndarray, margin: float) -> np.ndarray:
    """Whether points p [n, 2] lie in the rectangle with corners rect [4, 2] (grown by margin metres)."""
    u, w = rect[1] - rect[0], rect[3] - rect[0]
    a = (p - rect[0]) @ u / (u @ u)
    b = (p - rect[0]) @ w / (w @ w)
    mu, mw = margin / np.linalg.norm(u), margin / np.linalg.norm(w)
    return (a > -mu) & (a < 1 + mu) & (b > -mw) & (b < 1 + mw)


def test_pedestrians_use_sidewalks_and_crosswalks(dataset):
    crossing = waiting_then_walking = 0
    for scenario, _, _ in dataset:
        lanes = np.concatenate([[[q.x, q.y] for q in f.lane.polyline] for f in scenario.map_features
                                if f.HasField("lane")])
        crosswalks = [np.array([[q.x, q.y] for q in f.crosswalk.polygon]) for f in scenario.map_features
                      if f.HasField("crosswalk")]
        for t in scenario.tracks:
            if t.object_type != PEDESTRIAN:
                continue
            st = _states(t)
            v = st[:, 9] > 0
            p = st[v, :2]
            on_lane = torch.cdist(torch.from_numpy(p), torch.from_numpy(lanes)).min(dim=1).values.numpy() < 1.0
            on_crosswalk = np.zeros(len(p), dtype=bool)
            for cw in crosswalks:
                on_crosswalk |= _in_rectangle(p, cw, 0.5)
            assert not np.any(on_lane & ~on_crosswalk)  # never in a traffic lane outside a crosswalk
            crossing += bool(np.any(on_lane & on_crosswalk))
            speed = np.linalg.norm(st[v, 7:9], axis=1)
            still = speed < 0.2
            waiting_then_walking += bool(still[:10].all() and (speed[10:] > 0.8).any())
            assert speed.max() < 2.5
    assert crossing >= 10 and waiting_then_walking >= 3


def _turn_class(st: np.ndarray) -> str:
    last = np.nonzero(st[:, 9] > 0)[0][-1]
    dh = _wrap(st[last, 6] - st[CURRENT_INDEX, 6])
    return "left" if dh > np.pi / 6 else "right" if dh < -np.pi / 6 else "straight"


def test_turns_are_multimodal_given_history(dataset):
    # vehicle targets before the stop line at the current step, grouped by what the history shows:
    # layout, lane position (index, lane count), distance to the line (10 m bins), speed (5 m/s bins)
    groups = collections.defaultdict(list)
    speeds = collections.defaultdict(list)
    lateral = collections.defaultdict(list)
    accel = collections.defaultdict(list)
    for scenario, info, _ in dataset:
        for k, t in enumerate(scenario.tracks):
            ti = info.tracks[k]
            st = _states(t)
            if ti.kind != "vehicle" or not (3.0 < ti.to_stop_line < 30.0) or not st[:CURRENT_INDEX + 1, 9].all():
                continue
            if st[CURRENT_INDEX + 1:, 9].sum() < 40:
                continue
            speed = float(np.linalg.norm(st[CURRENT_INDEX, 7:9]))
            h0 = st[CURRENT_INDEX, 6]
            d0 = st[0, :2] - st[CURRENT_INDEX, :2]
            lateral[ti.turn].append(-np.sin(h0) * d0[0] + np.cos(h0) * d0[1])  # where the history started
            accel[ti.turn].append(speed - float(np.linalg.norm(st[CURRENT_INDEX - 5, 7:9])))
            if speed < 2.0:  # queued or stopped: no decision pending in the next seconds
                continue
            key = (info.layout, ti.lane_index, ti.num_lanes, int(ti.to_stop_line // 10), int(speed // 5))
            groups[key].append(_turn_class(st))
            speeds[ti.turn].append(speed)
            # the history does not turn: heading over the first 1.1 s changes by < 3 degrees
            assert abs(_wrap(st[CURRENT_INDEX, 6] - st[0, 6])) < np.radians(3.0)
    total = sum(len(g) for g in groups.values())
    ambiguous = 0
    for g in groups.values():
        freq = collections.Counter(g)
        if len(g) >= 3 and sum(1 for c in freq.values() if c / len(g) >= 0.15) >= 2:
            ambiguous += len(g)
    assert total > 150
    assert ambiguous / total > 0.3, (ambiguous, total)
    # same approach speed whatever the turn (the decision is not visible in the history)
    for turn in ("left", "right"):
        assert abs(np.mean(speeds[turn]) - np.mean(speeds["straight"])) < 1.5
        assert abs(np.mean(accel[turn]) - np.mean(accel["straight"])) < 0.3  # no early braking for turns
        assert abs(np.mean(lateral[turn]) - np.mean(lateral["straight"])) < 0.05  # no drift to the turn side
    classes = collections.Counter(c for g in groups.values() for c in g)
    assert classes["left"] > 0.05 * total and classes["right"] > 0.05 * total


def test_cli_rejects_bad_arguments(tmp_path, capsys):
    from flows.cli import main

    assert main(["synth", "--out", str(tmp_path), "--num-scenes", "0", "--seed", "1"]) == 2
    assert "--num-scenes" in capsys.readouterr().err
    assert main(["synth", "--out", str(tmp_path), "--num-scenes", "2", "--seed", "1", "--shards", "3"]) == 2
    assert main(["synth", "--out", str(tmp_path), "--num-scenes", "2", "--seed", "1", "--shards", "2"]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["synth-00000-of-00002.tfrecord",
                                                          "synth-00001-of-00002.tfrecord"]


def _map_raw(feature) -> tuple[str, np.ndarray]:
    kind = feature.WhichOneof("feature_data")
    sub = getattr(feature, kind)
    if kind == "stop_sign":
        return kind, np.array([[sub.position.x, sub.position.y]])
    pts = sub.polygon if kind == "crosswalk" else sub.polyline
    raw = np.array([[q.x, q.y] for q in pts])
    return kind, np.concatenate([raw, raw[:1]]) if kind == "crosswalk" else raw


def test_round_trip_through_prep_and_dump(tmp_path):
    """Generator ground truth == `flows prep` + `flows prep dump` output, positions to 1e-6 m."""
    from flows.cli import main

    raw_dir, prep_dir = tmp_path / "raw", tmp_path / "prep"
    write_synth(raw_dir, 4, seed=5, shards=2)
    assert main(["prep", "--input", str(raw_dir / "*.tfrecord"), "--output", str(prep_dir), "--split", "val",
                 "--no-progress"]) == 0
    scenarios = [scenario_pb2.Scenario.FromString(r.data) for p in sorted(raw_dir.glob("*.tfrecord"))
                 for r in iter_records(p)]
    for scenario in scenarios:
        out = tmp_path / f"{scenario.scenario_id}.npz"
        assert main(["prep", "dump", "--data", str(prep_dir), "--scenario-id", scenario.scenario_id,
                     "--out", str(out)]) == 0
        d = np.load(out)
        sdc = _states(scenario.tracks[scenario.sdc_track_index])
        origin = d["origin"]
        assert origin[0] == sdc[CURRENT_INDEX, 0] and origin[1] == sdc[CURRENT_INDEX, 1]

        def tol(p: np.ndarray) -> float:
            # the bound, flat: fixed-point micrometre storage keeps every position within it
            return 1e-6

        by_id = {t.id: (k, t) for k, t in enumerate(scenario.tracks)}
        expected_ids = {t.id for t in scenario.tracks if any(s.valid for s in t.states[:CURRENT_INDEX + 1])}
        targets = [scenario.tracks[r.track_index].id for r in scenario.tracks_to_predict]
        assert set(d["track_ids"].tolist()) == expected_ids | set(targets)
        assert d["target_track_ids"].tolist() == targets
        for a, tid in enumerate(d["track_ids"].tolist()):
            k, t = by_id[tid]
            st = _states(t)
            assert d["object_types"][a] == t.object_type and d["is_sdc"][a] == (k == scenario.sdc_track_index)
            hv = st[:CURRENT_INDEX + 1, 9] > 0
            assert np.array_equal(d["history_valid"][a], hv)
            err = np.linalg.norm(d["history_xy"][a][hv] - st[:CURRENT_INDEX + 1][hv, :2], axis=-1)
            assert np.all(err <= tol(st[:CURRENT_INDEX + 1][hv, :2]))
        for n, tid in enumerate(targets):
            st = _states(by_id[tid][1])[CURRENT_INDEX + 1:]
            fv = st[:, 9] > 0
            assert np.array_equal(d["future_valid"][n], fv)
            err = np.linalg.norm(d["future_xy"][n][fv] - st[fv, :2], axis=-1)
            assert np.all(err <= tol(st[fv, :2]))
        features = {f.id: _map_raw(f) for f in scenario.map_features}
        seen: dict[int, set] = collections.defaultdict(set)
        for m, fid in enumerate(d["map_feature_ids"].tolist()):
            kind, raw = features[fid]
            seen[fid].add(-1)
            pts = d["map_points_xy"][m][d["map_point_valid"][m]]
            if kind == "crosswalk":  # closed polygon: every corner, then the first again
                assert len(pts) == len(raw) and np.all(np.linalg.norm(pts - raw, axis=-1) <= tol(pts))
                seen[fid].update(range(len(raw)))
                continue
            dist = np.linalg.norm(pts[:, None] - raw[None], axis=-1)  # [p, n]
            idx = dist.argmin(axis=1)
            assert np.all(dist[np.arange(len(pts)), idx] <= tol(pts)), (kind, fid)
            assert np.all(np.diff(idx) > 0) or kind == "stop_sign"  # points keep their order
            seen[fid].update(idx.tolist())
        assert set(seen) == set(features)  # every map feature reaches the prepared scene
        for fid, (_kind, raw) in features.items():
            assert {0, len(raw) - 1} <= seen[fid]  # both ends of every polyline survive


TO_LINE = 45.0  # metres from the probe vehicle's start to the stop line


def _single_vehicle(control: str, state, to_line: float, wait: float = 1.0, yellow_u: float = 0.5):
    """One vehicle approaching a straight connector of a fresh network with the given control.

    `state`: the signal state of every step, or an array of states per step [121].
    """
    import itertools

    from data_prep.synth.behaviour import CONTROL_SIGNAL, CONTROL_STOP, AgentSpec, build_route
    from data_prep.synth.pedestrians import PedestrianTracks
    from data_prep.synth.road_network import build_network
    from data_prep.synth.traffic_sim import SimScene, simulate

    for seed in range(100):
        ids = itertools.count(1)
        net = build_network(np.random.default_rng(seed), lambda ids=ids: next(ids))
        if net.control == {"signal": "signal", "stop": "stop_all"}[control]:
            break
    lane = next(ln for ln in net.approach_lanes() if not ln.is_bike
                and (control != "stop" or ln.arm in net.stop_controlled_arms)
                and any(c.turn == "straight" for c in net.connectors_from(ln.id)))
    conn = next(c for c in net.connectors_from(lane.id) if c.turn == "straight")
    route = build_route(net, lane.id, conn.id)
    code = CONTROL_SIGNAL if control == "signal" else CONTROL_STOP
    spec = AgentSpec("vehicle", route, route.s_line - to_line, 12.0, 12.0, 2.0, 2.5, 1.4, 2.0, 4.8, 1.9, 1.6, code,
                     net.arms[lane.arm].road, yellow_u, wait, 0.0)
    steps = 121
    peds = PedestrianTracks(np.zeros((0, steps, 2)), np.zeros((0, steps)), np.zeros((0, steps, 2)),
                            np.zeros((0, steps), dtype=bool), np.zeros((0, 3)))
    signal = np.broadcast_to(np.asarray(state)[..., None], (steps, 2)).copy() if control == "signal" else None
    res = simulate([SimScene([spec], peds, signal)], steps, 0)[0]
    front_gap = route.s_line - res.s[0] - 0.5 * spec.length  # [T] metres from the front bumper to the line
    speed = np.linalg.norm(res.velocity[0], axis=-1)
    return front_gap, speed


def test_vehicle_stops_at_red_and_goes_at_green():
    gap, speed = _single_vehicle("signal", 4, to_line=TO_LINE)
    assert gap.min() > -0.2 and speed[-1] < 0.1  # stopped at (not past) the line
    assert gap[-1] < 4.0  # and close to it, not far back
    gap, speed = _single_vehicle("signal", 6, to_line=TO_LINE)
    assert gap[-1] < -20.0 and speed[-20:].min() > 5.0  # green: through without stopping


def test_yellow_light_stop_or_go_depends_on_the_driver():
    # yellow when the car (12 m/s) is ~30 m from the line: stopping needs ~2.4 m/s^2, a real choice
    plan = np.full(121, 6)
    plan[12:42], plan[42:] = 5, 4
    gap_go, _ = _single_vehicle("signal", plan, to_line=TO_LINE, yellow_u=0.05)
    gap_stop, speed_stop = _single_vehicle("signal", plan, to_line=TO_LINE, yellow_u=0.95)
    assert 25.0 < gap_go[12] < 35.0
    assert gap_go[-1] < -20.0  # drove through on yellow
    assert gap_stop.min() > -0.2 and speed_stop[-1] < 0.1  # stopped at the line


def test_vehicle_serves_stop_sign_then_proceeds():
    gap, speed = _single_vehicle("stop", 0, to_line=TO_LINE, wait=1.0)
    at_line = (gap > -0.2) & (gap < 4.0) & (speed < 0.3)
    assert at_line.sum() >= 10  # a full stop of at least the 1 s wait at the line
    assert gap[-1] < -5.0  # then drives on
