"""Synthetic WOMD scenes: road network, signals, traffic, pedestrians -> `Scenario` bytes / protos.

Scene `index` of seed `seed` depends only on (seed, index): its random draws come from
`numpy.random.default_rng([seed, index])` and the batched simulation treats scenes independently,
so any batching or sharding gives the same bytes. Its scenario_id is `f"{seed:08x}{index:08x}"`
(`synth_scenario_id`, `parse_scenario_id`), so `regenerate(seed, index)` rebuilds it from the id alone
with everything the generator knew (the oracle's input, `data_prep.synth.oracle`).
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from data_prep.proto import scenario_pb2
from data_prep.synth import scenario_builder as sb
from data_prep.synth.behaviour import spawn_traffic
from data_prep.synth.geometry import wrap_angle
from data_prep.synth.pedestrians import PedestrianPlan, draw_pedestrians, move_pedestrians
from data_prep.synth.road_network import PARKING_OFFSET, RoadNetwork, build_network
from data_prep.synth.traffic_lights import signal_plan
from data_prep.synth.traffic_sim import SimResult, SimScene, simulate

NUM_STEPS = 91
CURRENT_INDEX = 10
WARMUP = 30  # simulated steps before the first recorded one (queues form, speeds settle)
BATCH = 16
MAX_TARGETS = 8
VEHICLE, PEDESTRIAN, CYCLIST = 1, 2, 3
ID_LIMIT = 2**32  # seeds and indices fit the 8 hex digits each of the scenario_id
NOISE_SIGMA, NOISE_RHO = 0.02, 0.9  # AR(1) measurement noise of positions (m, per-step correlation)


@dataclass
class TrackInfo:
    """Generator ground truth about one track that the proto does not carry."""

    kind: str  # "vehicle" | "cyclist" | "pedestrian" | "parked" (a static vehicle)
    turn: str | None  # route turn of vehicles and cyclists
    arm: int
    lane_index: int
    num_lanes: int
    to_stop_line: float  # metres along the route from the agent centre to the stop line, current step


@dataclass
class SceneInfo:
    """Per scene: network layout and per-track ground truth (same order as Scenario.tracks)."""

    layout: str  # "4way" | "T"
    control: str
    tracks: list[TrackInfo]


@dataclass
class _Setup:
    index: int
    rng: np.random.Generator
    net: RoadNetwork
    sim: SimScene
    feature_ids: Iterator[int]
    bias: dict[str, float]  # per-scene turn preference the routes were drawn with
    ped_plans: list[PedestrianPlan]
    times: np.ndarray  # [WARMUP + NUM_STEPS] s, 0 = first recorded step


@dataclass
class Frame:
    """Local scene frame -> global frame: rotation by phi, then translation; z of the ground."""

    phi: float
    origin: np.ndarray  # [2]
    z0: float

    def to_global(self, p: np.ndarray) -> np.ndarray:
        """Local xy [..., 2] -> global xy."""
        c, si = np.cos(self.phi), np.sin(self.phi)
        rot = np.array([[c, -si], [si, c]])
        return p @ rot.T + self.origin


@dataclass
class Observation:
    """How the simulated scene became the Scenario: track order and ids, measurement noise, frame, targets."""

    order: list[int]  # simulated object (vehicles + cyclists, then pedestrians, then parked) of each track
    track_ids: np.ndarray  # [len(order)]
    noise_xy: np.ndarray  # [A, NUM_STEPS, 2] AR(1) position noise of every simulated object (local frame)
    frame: Frame
    targets: list[int]  # track rows of tracks_to_predict


@dataclass
class SceneWorld:
    """Everything the generator knew about one scene: inputs, simulation (state at the current step), output."""

    seed: int
    index: int
    net: RoadNetwork
    sim: SimScene
    bias: dict[str, float]
    ped_plans: list[PedestrianPlan]
    times: np.ndarray
    result: SimResult  # every simulated step; `result.state` at the start of step WARMUP + CURRENT_INDEX
    observation: Observation
    payload: bytes
    info: SceneInfo


def synth_scenario_id(seed: int, index: int) -> str:
    """The scenario_id of scene `index` of `seed`: 16 hex digits, seed then index (WOMD ids are 16 hex digits too)."""
    if not (0 <= seed < ID_LIMIT and 0 <= index < ID_LIMIT):
        raise ValueError(f"synthetic scenes need 0 <= seed, index < 2**32 (got seed {seed}, index {index})")
    return f"{seed:08x}{index:08x}"


def parse_scenario_id(scenario_id: str) -> tuple[int, int]:
    """(seed, index) that a synthetic scenario_id names; ValueError if it is not 16 hex digits.

    Any 16-hex-digit id parses (real WOMD ids too): whether the scene really is that synthetic
    scene is for the caller to check (`regenerate(seed, index).payload` against its bytes).
    """
    if len(scenario_id) != 16 or any(c not in "0123456789abcdef" for c in scenario_id):
        raise ValueError(f"scenario_id {scenario_id!r} is not a flows synth id (16 lower-case hex digits: seed, index)")
    return int(scenario_id[:8], 16), int(scenario_id[8:], 16)


def _setup(seed: int, index: int) -> _Setup:
    rng = np.random.default_rng([seed, index])
    ids = itertools.count(int(rng.integers(1, 400)))
    net = build_network(rng, lambda: next(ids))
    traffic = spawn_traffic(rng, net, {})
    times = (np.arange(WARMUP + NUM_STEPS) - WARMUP) * 0.1
    plans = draw_pedestrians(rng, net, times)
    peds = move_pedestrians(net, plans, times)
    signal = signal_plan(rng, WARMUP + NUM_STEPS, -WARMUP) if net.control == "signal" else None
    return _Setup(index, rng, net, SimScene(traffic.agents, peds, signal), ids, traffic.bias, plans, times)


def _ar_noise(rng: np.random.Generator, shape: tuple[int, ...], sigma: float, rho: float = NOISE_RHO) -> np.ndarray:
    """Temporally correlated measurement noise along axis 1 (so finite differences stay smooth)."""
    e = rng.normal(0.0, sigma * np.sqrt(1 - rho**2), size=shape)
    out = np.empty(shape)
    out[:, 0] = rng.normal(0.0, sigma, size=(shape[0],) + shape[2:])
    for t in range(1, shape[1]):
        out[:, t] = rho * out[:, t - 1] + e[:, t]
    return out


@dataclass
class _Objects:
    """Recorded steps of every simulated object (vehicles + cyclists, pedestrians, parked), local frame."""

    xy: np.ndarray  # [A, NUM_STEPS, 2]
    heading: np.ndarray
    vel: np.ndarray
    valid: np.ndarray
    size: np.ndarray  # [A, 3]
    types: np.ndarray  # [A]
    infos: list[TrackInfo]


def _objects(setup: _Setup, rng: np.random.Generator, sim_xy, sim_h, sim_vel, sim_s) -> _Objects:
    """The recorded window of the simulation, the pedestrians and the (drawn here) parked cars."""
    net, sc = setup.net, setup.sim
    rec = slice(WARMUP, WARMUP + NUM_STEPS)
    agents = sc.agents
    peds = sc.pedestrians
    nv, npd = len(agents), peds.xy.shape[0]
    park_xy, park_h, park_size = _parked_cars(rng, net)
    npk = len(park_xy)
    xy = np.concatenate([sim_xy[:, rec], peds.xy[:, rec], np.repeat(park_xy[:, None], NUM_STEPS, 1)])  # [A, 91, 2]
    heading = np.concatenate([sim_h[:, rec], peds.heading[:, rec], np.repeat(park_h[:, None], NUM_STEPS, 1)])
    vel = np.concatenate([sim_vel[:, rec], peds.velocity[:, rec], np.zeros((npk, NUM_STEPS, 2))])
    s = sim_s[:, rec]
    valid_v = np.array([(s[i] >= a.route.s_map_start) & (s[i] <= a.route.s_map_end) | a.is_sdc
                        for i, a in enumerate(agents)]).reshape(nv, NUM_STEPS)
    valid = np.concatenate([valid_v, peds.valid[:, rec], np.ones((npk, NUM_STEPS), dtype=bool)])
    size = np.concatenate([np.array([[a.length, a.width, a.height] for a in agents]).reshape(nv, 3), peds.size,
                           park_size])
    types = np.array([VEHICLE if a.kind == "vehicle" else CYCLIST for a in agents] + [PEDESTRIAN] * npd
                     + [VEHICLE] * npk)
    infos = [TrackInfo(a.kind, a.route.turn, a.route.arm, _lane_index(net, a), net.arms[a.route.arm].num_lanes,
                       float(a.route.s_line - s[i, CURRENT_INDEX])) for i, a in enumerate(agents)]
    infos += [TrackInfo("pedestrian", None, -1, -1, 0, float("nan")) for _ in range(npd)]
    infos += [TrackInfo("parked", None, -1, -1, 0, float("nan")) for _ in range(npk)]
    return _Objects(xy, heading, vel, valid, size, types, infos)


def _measure(rng: np.random.Generator, obj: _Objects) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Measurement noise: smooth position error, small velocity and heading jitter -> xy, vel, heading, xy noise."""
    n = len(obj.types)
    noise_xy = _ar_noise(rng, (n, NUM_STEPS, 2), NOISE_SIGMA)
    xy = obj.xy + noise_xy
    vel = obj.vel + rng.normal(0.0, 0.02, size=obj.vel.shape)
    heading = obj.heading + rng.normal(0.0, 0.004, size=obj.heading.shape)
    return xy, vel, heading, noise_xy


def _frame(rng: np.random.Generator) -> Frame:
    """A random global pose of the scene."""
    phi = rng.uniform(-np.pi, np.pi)
    origin = rng.uniform(-8000.0, 8000.0, size=2)
    z0 = rng.uniform(-200.0, 200.0)
    return Frame(phi, origin, z0)


def _finish_world(setup: _Setup, sim_xy, sim_h, sim_vel, sim_s, seed: int) -> tuple[bytes, SceneInfo, Observation]:
    rng = np.random.default_rng([seed, setup.index, 1])
    net, sc = setup.net, setup.sim
    agents = sc.agents
    obj = _objects(setup, rng, sim_xy, sim_h, sim_vel, sim_s)
    types, valid, size, infos = obj.types, obj.valid, obj.size, obj.infos
    xy, vel, heading, noise_xy = _measure(rng, obj)

    n = len(types)
    keep = valid.any(axis=1)
    sdc_agent = next(i for i, a in enumerate(agents) if a.is_sdc)
    order = [int(i) for i in rng.permutation(n) if keep[i]]
    track_ids = rng.choice(np.arange(1, 10000), size=len(order), replace=False)

    frame = _frame(rng)
    phi, z0 = frame.phi, frame.z0
    c, si = np.cos(phi), np.sin(phi)
    rot = np.array([[c, -si], [si, c]])

    tracks = []
    for row, i in enumerate(order):
        g = frame.to_global(xy[i])
        v = vel[i] @ rot.T
        vals = np.zeros((NUM_STEPS, 9))
        vals[:, 0:2] = g
        vals[:, 2] = z0 + 0.5 * size[i, 2]
        vals[:, 3:6] = size[i]
        vals[:, 6] = wrap_angle(heading[i] + phi)
        vals[:, 7:9] = v
        vals[~valid[i]] = 0.0
        tracks.append(sb.TrackData(int(track_ids[row]), int(types[i]), vals, valid[i]))
    sdc_row = order.index(sdc_agent)

    targets = _choose_targets(rng, order, valid, types, infos, xy, vel)
    ttp = [(row, 1 if rng.random() < 0.75 else 2) for row in targets]
    ooi = []
    if len(targets) >= 2 and rng.random() < 0.3:
        ooi = [int(track_ids[r]) for r in rng.choice(targets, size=2, replace=False)]

    data = sb.ScenarioData(
        scenario_id=synth_scenario_id(seed, setup.index),
        timestamps=np.arange(NUM_STEPS) / 10.0,
        current_time_index=CURRENT_INDEX,
        tracks=tracks,
        sdc_track_index=sdc_row,
        objects_of_interest=ooi,
        tracks_to_predict=ttp,
    )
    data.map_features, stop_points = _map_features(net, setup.feature_ids, frame.to_global, z0)
    data.dynamic_states = _dynamic_states(net, sc.signal, stop_points)
    info = SceneInfo("4way" if len(net.arms) == 4 else "T", net.control, [infos[i] for i in order])
    return sb.encode_scenario(data), info, Observation(order, track_ids, noise_xy, frame, list(targets))


def _finish(setup: _Setup, sim_xy, sim_h, sim_vel, sim_s, seed: int) -> tuple[bytes, SceneInfo]:
    payload, info, _ = _finish_world(setup, sim_xy, sim_h, sim_vel, sim_s, seed)
    return payload, info


def _parked_cars(rng: np.random.Generator, net: RoadNetwork) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Static vehicles on the parking strips beside the arms: xy [K, 2], heading [K], size [K, 3]."""
    xy, heading, size = [], [], []
    for _ in range(int(rng.choice([0, 1, 2, 3, 4, 6, 8, 10]))):
        arm = net.arms[int(rng.integers(len(net.arms)))]
        side = 1.0 if rng.random() < 0.5 else -1.0
        s = rng.uniform(net.s_stop + 8.0, arm.length - 3.0)
        p = arm.point(s, side * (arm.half_width + PARKING_OFFSET))
        # parked with the traffic of its side: inbound on +n, outbound on -n
        h = arm.theta + (np.pi if side > 0 else 0.0) + rng.normal(0.0, 0.03)
        if all(np.linalg.norm(p - q) > 6.5 for q in xy):
            xy.append(p)
            heading.append(h)
            size.append([rng.uniform(4.2, 5.3), rng.uniform(1.8, 2.1), rng.uniform(1.4, 1.9)])
    return np.array(xy).reshape(-1, 2), np.array(heading), np.array(size).reshape(-1, 3)


def _lane_index(net: RoadNetwork, agent) -> int:
    p = agent.route.path[int(agent.route.s_map_start / 0.5) + 2]
    best = min(net.approach_lanes(agent.route.arm), key=lambda ln: float(np.linalg.norm(ln.polyline[0] - p)))
    return best.index


def _choose_targets(rng, order, valid, types, infos, xy, vel) -> list[int]:
    """Up to 8 rows: valid now with long futures; some pedestrians and cyclists, then vehicles near the junction."""
    future = valid[:, CURRENT_INDEX + 1:].sum(axis=1)
    # the first vehicle of each approach lane queue is the one whose turn comes up soonest
    leaders: dict[tuple[int, int], tuple[float, int]] = {}
    for i, ti in enumerate(infos):
        if ti.kind in ("vehicle", "cyclist") and ti.to_stop_line > 0.0:
            key = (ti.arm, ti.lane_index)
            if key not in leaders or ti.to_stop_line < leaders[key][0]:
                leaders[key] = (ti.to_stop_line, i)
    leader_set = {i for _, i in leaders.values()}
    rows = {t: [] for t in (VEHICLE, PEDESTRIAN, CYCLIST)}
    for row, i in enumerate(order):
        if valid[i, CURRENT_INDEX] and future[i] >= 40:
            speed = float(np.hypot(*vel[i, CURRENT_INDEX]))
            ok = valid[i, CURRENT_INDEX:]
            travel = float(np.linalg.norm(np.diff(xy[i, CURRENT_INDEX:][ok], axis=0), axis=1).sum())
            near = infos[i].kind != "pedestrian" and 0.0 < infos[i].to_stop_line < 30.0
            score = (future[i] / 80.0 + (2.0 if near else 0.0) + (1.0 if speed > 2.0 else 0.0)
                     + min(travel / 20.0, 2.0) + (1.5 if i in leader_set else 0.0) + rng.random())
            rows[int(types[i])].append((score, row))
    for t in rows:
        rows[t].sort(reverse=True)
    want = int(rng.integers(3, MAX_TARGETS + 1))
    chosen = [r for _, r in rows[PEDESTRIAN][: int(rng.integers(0, 3))]]
    chosen += [r for _, r in rows[CYCLIST][: int(rng.integers(1, 3))]]
    chosen += [r for _, r in rows[VEHICLE]]
    return chosen[:want] if len(chosen) >= want else chosen[:MAX_TARGETS]


def _map_features(net: RoadNetwork, ids, to_global, z0: float) -> tuple[list[bytes], dict[int, np.ndarray]]:
    def xyz(p: np.ndarray) -> np.ndarray:
        return np.concatenate([to_global(p), np.full((len(p), 1), z0)], axis=1)

    out = []
    stop_points = {}
    for lane in net.lanes.values():
        pts = xyz(lane.polyline)
        out.append(sb.encode_lane(lane.id, pts, lane.lane_type, lane.speed_limit_mph, lane.kind == "connector",
                                  lane.entry, lane.exit))
        if lane.kind == "connector":
            stop_points[lane.id] = pts[0]
    for kind, poly in net.road_lines:
        out.append(sb.encode_polyline_feature(next(ids), 4, kind, xyz(poly)))
    for kind, poly in net.road_edges:
        out.append(sb.encode_polyline_feature(next(ids), 5, kind, xyz(poly)))
    for _arm, poly in net.crosswalks:
        out.append(sb.encode_crosswalk(next(ids), xyz(poly)))
    for fid, pos, lanes in net.stop_signs:
        out.append(sb.encode_stop_sign(fid, lanes, xyz(pos[None])[0]))
    return out, stop_points


def _dynamic_states(net: RoadNetwork, signal: np.ndarray | None, stop_points) -> list:
    if signal is None:
        return [[] for _ in range(NUM_STEPS)]
    conns = [ln for ln in net.lanes.values() if ln.kind == "connector"]
    roads = [net.arms[ln.arm].road for ln in conns]
    return [[(ln.id, int(signal[WARMUP + t, r]), stop_points[ln.id]) for ln, r in zip(conns, roads, strict=True)]
            for t in range(NUM_STEPS)]


def generate_batch(seed: int, indices: list[int]) -> list[tuple[bytes, SceneInfo]]:
    """Serialised scenes (and their ground-truth info) for the given scene indices of a seed."""
    for i in indices:
        synth_scenario_id(seed, i)  # range check before any work
    setups = [_setup(seed, i) for i in indices]
    results = simulate([st.sim for st in setups], WARMUP + NUM_STEPS, WARMUP)
    return [_finish(st, r.xy, r.heading, r.velocity, r.s, seed) for st, r in zip(setups, results, strict=True)]


def regenerate(seed: int, index: int) -> SceneWorld:
    """Scene `index` of `seed` again, with everything the generator knew (the oracle's starting point)."""
    st = _setup(seed, index)
    res = simulate([st.sim], WARMUP + NUM_STEPS, WARMUP, capture=WARMUP + CURRENT_INDEX)[0]
    payload, info, obs = _finish_world(st, res.xy, res.heading, res.velocity, res.s, seed)
    return SceneWorld(seed, index, st.net, st.sim, st.bias, st.ped_plans, st.times, res, obs, payload, info)


def generate_scenario_bytes(num_scenes: int, seed: int, start: int = 0) -> Iterator[bytes]:
    """Serialised Scenario protos of scenes start .. start + num_scenes - 1."""
    for b in range(start, start + num_scenes, BATCH):
        for payload, _ in generate_batch(seed, list(range(b, min(b + BATCH, start + num_scenes)))):
            yield payload


def generate_scenarios(num_scenes: int, seed: int) -> Iterator[scenario_pb2.Scenario]:
    """Synthetic WOMD scenarios (parsed protos), deterministic in (num_scenes, seed)."""
    for payload in generate_scenario_bytes(num_scenes, seed):
        yield scenario_pb2.Scenario.FromString(payload)


def generate_scene(seed: int, index: int) -> tuple[scenario_pb2.Scenario, SceneInfo]:
    """One scene by index, with its generator ground truth."""
    payload, info = generate_batch(seed, [index])[0]
    return scenario_pb2.Scenario.FromString(payload), info


def shard_paths(out_dir: str | Path, shards: int) -> list[Path]:
    """File names of the shards: DIR/synth-00000-of-0000K.tfrecord."""
    return [Path(out_dir) / f"synth-{k:05d}-of-{shards:05d}.tfrecord" for k in range(shards)]


def _write_shard(path: Path, count: int, seed: int, start: int, on_scene: Callable[[], None] | None = None) -> int:
    from data_prep.tfrecord import write_records

    def scenes() -> Iterator[bytes]:
        for payload in generate_scenario_bytes(count, seed, start):
            yield payload
            if on_scene is not None:
                on_scene()

    return write_records(path, scenes())


def write_synth(out_dir: str | Path, num_scenes: int, seed: int, shards: int = 1, workers: int = 1,
                on_scenes: Callable[[int], None] | None = None) -> list[Path]:
    """Write num_scenes scenes split over `shards` TFRecord files (contiguous index ranges), atomically.

    `workers` > 1 writes shards in parallel processes; the bytes are the same either way. `on_scenes(n)`
    (a progress hook) is called as scenes are written: per scene in process, per finished shard with workers.
    """
    if num_scenes < 0 or shards < 1 or workers < 1:
        raise ValueError(f"num_scenes must be >= 0, shards and workers >= 1 (got {num_scenes}, {shards}, {workers})")
    if not 0 <= seed < ID_LIMIT or num_scenes > ID_LIMIT:
        raise ValueError(f"seed must be in 0 .. 2**32 - 1 and num_scenes <= 2**32 (got {seed}, {num_scenes})")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    bounds = np.linspace(0, num_scenes, shards + 1).round().astype(int)
    paths = shard_paths(out, shards)
    jobs = [(path, int(bounds[k + 1] - bounds[k]), seed, int(bounds[k])) for k, path in enumerate(paths)]
    if workers == 1 or shards == 1:
        one = (lambda: on_scenes(1)) if on_scenes is not None else None
        for job in jobs:
            _write_shard(*job, on_scene=one)
    else:
        from concurrent.futures import ProcessPoolExecutor, as_completed

        with ProcessPoolExecutor(max_workers=min(workers, shards)) as pool:
            futures = {pool.submit(_write_shard, *job): job[1] for job in jobs}
            for done in as_completed(futures):
                done.result()
                if on_scenes is not None:
                    on_scenes(futures[done])
    return paths
