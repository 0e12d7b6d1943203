"""Driver behaviour: route (turn) choice, spawning, desired speeds and the longitudinal controller.

The turn is drawn independently of the approach speed and position: what the first 1.1 s show
(lane, speed, queue) does not tell which way a vehicle will go. Curve slowing only starts once
the future begins (see `traffic_sim`), and the stop-or-go choice at a yellow light is drawn from
a per-driver threshold.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from data_prep.synth.geometry import resample
from data_prep.synth.kinematics import PATH_SPACING, speed_limit_profile
from data_prep.synth.road_network import MPH, TURNS, RoadNetwork

PATH_POINTS = 1200  # 600 m of path per agent: covers the warm-up and 9 s at any speed
EXTEND_IN = 50.0  # metres of straight road before the map starts (agents appear late)

LATERAL_ACCEL = 2.5  # m/s^2 drivers accept in curves
PROFILE_DECEL = 2.5  # m/s^2 used to slow ahead of curves
CONTROL_NONE, CONTROL_SIGNAL, CONTROL_STOP = 0, 1, 2
BASE_TURN_WEIGHT = {"left": 0.4, "straight": 0.33, "right": 0.35}
TURN_PRIORITY = {"straight": 2.0, "right": 1.0, "left": 0.0}  # vehicles: who goes first in a mutual conflict
STOP_WAIT_RANGE = {"vehicle": (0.2, 1.5), "cyclist": (0.0, 1.5)}  # s a driver waits at a stop sign (uniform)


@dataclass
class Route:
    """Path of one approach lane + connector + exit lane, with the arc lengths of its landmarks."""

    path: np.ndarray  # [PATH_POINTS, 2]
    heading: np.ndarray  # [PATH_POINTS]
    vlim_full: np.ndarray  # [PATH_POINTS] curve-speed profile
    s_line: float  # stop line (end of the approach lane)
    s_exit: float  # end of the connector
    s_map_start: float
    s_map_end: float
    turn: str
    arm: int
    is_bike: bool
    approach_id: int = -1  # lane ids of the route (the oracle re-draws the connector)
    connector_id: int = -1
    offset: float = 0.0  # lateral shift of the path (cyclists at the kerb)


@dataclass
class AgentSpec:
    """Everything the simulator needs for one vehicle or cyclist."""

    kind: str  # "vehicle" | "cyclist"
    route: Route
    s0: float
    v_init: float
    v_des: float
    a_max: float
    b_comf: float
    headway: float
    min_gap: float
    length: float
    width: float
    height: float
    control: int
    road: int
    yellow_u: float
    stop_wait: float
    priority: float
    is_sdc: bool = False


def build_route(net: RoadNetwork, approach_id: int, connector_id: int, offset: float = 0.0) -> Route:
    """Concatenate approach, connector and exit lane, extend straight at both ends, resample.

    `offset` shifts the path to the right of the direction of travel (cyclists keep to the kerb).
    """
    a = net.lanes[approach_id]
    c = net.lanes[connector_id]
    x = net.lanes[c.exit[0]]
    d_in = a.polyline[1] - a.polyline[0]
    d_in /= np.linalg.norm(d_in)
    d_out = x.polyline[-1] - x.polyline[-2]
    d_out /= np.linalg.norm(d_out)
    pre = np.stack([a.polyline[0] - EXTEND_IN * d_in, a.polyline[0]])
    chain = [pre, a.polyline[1:], c.polyline[1:], x.polyline[1:]]
    s_line = EXTEND_IN + _length(a.polyline)
    s_exit = s_line + _length(c.polyline)
    s_map_end = s_exit + _length(x.polyline)
    pts = np.concatenate(chain)
    if offset:
        d = np.gradient(pts, axis=0)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        pts = pts + offset * np.stack([d[:, 1], -d[:, 0]], axis=1)
    pts = resample(pts)
    missing = PATH_POINTS - len(pts)
    tail = pts[-1] + d_out * PATH_SPACING * np.arange(1, missing + 1)[:, None]
    path = np.concatenate([pts, tail])[:PATH_POINTS]
    d = np.gradient(path, axis=0)
    heading = np.arctan2(d[:, 1], d[:, 0])
    lat, decel = np.array(LATERAL_ACCEL), np.array(PROFILE_DECEL)
    vlim_full = speed_limit_profile(heading, lat, decel)
    return Route(path, heading, vlim_full, s_line, s_exit, EXTEND_IN, s_map_end, c.turn or "straight", a.arm, a.is_bike,
                 approach_id, connector_id, offset)


def _length(polyline: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(polyline, axis=0), axis=1).sum())


def turn_bias(rng: np.random.Generator) -> dict[str, float]:
    """Per-scene preference among turns (some scenes see mostly left turns, others mostly straight)."""
    return {t: BASE_TURN_WEIGHT[t] * float(np.exp(rng.normal(0.0, 0.6))) for t in TURNS}


def connector_probabilities(net: RoadNetwork, approach_id: int, bias: dict[str, float]) -> tuple[list[int], np.ndarray]:
    """Connector ids leaving an approach lane and the chance of each under the scene's turn bias."""
    options = net.connectors_from(approach_id)
    w = np.array([bias[c.turn] for c in options])
    return [c.id for c in options], w / w.sum()


def choose_connector(rng: np.random.Generator, net: RoadNetwork, approach_id: int,
                     bias: dict[str, float]) -> int:
    """Draw the connector (turn) a driver on this approach lane takes."""
    ids, p = connector_probabilities(net, approach_id, bias)
    return ids[int(rng.choice(len(ids), p=p))]


@dataclass
class Traffic:
    """A scene's vehicles and cyclists and the per-scene turn bias their routes were drawn with."""

    agents: list[AgentSpec]
    bias: dict[str, float]


def spawn_agents(rng: np.random.Generator, net: RoadNetwork, routes: dict) -> list[AgentSpec]:
    """Vehicles queued or driving on every approach lane, a few cyclists, and the SDC."""
    return spawn_traffic(rng, net, routes).agents


def spawn_traffic(rng: np.random.Generator, net: RoadNetwork, routes: dict) -> Traffic:
    """`spawn_agents` with the scene's turn bias (the oracle re-draws turns from it)."""
    bias = turn_bias(rng)
    density = rng.uniform(0.8, 3.0)  # vehicles per approach lane
    agents: list[AgentSpec] = []

    def route_for(lane_id: int, offset: float = 0.0) -> Route:
        cid = choose_connector(rng, net, lane_id, bias)
        key = (lane_id, cid, offset)
        if key not in routes:
            routes[key] = build_route(net, lane_id, cid, offset)
        return routes[key]

    car_lanes = [ln for ln in net.approach_lanes() if not ln.is_bike and ln.exit]
    sdc_lane = car_lanes[int(rng.integers(len(car_lanes)))]
    for lane in car_lanes:
        count = int(rng.poisson(density)) + (1 if lane is sdc_lane else 0)
        arm = net.arms[lane.arm]
        s_line = EXTEND_IN + arm.length - net.s_stop
        positions = np.sort(rng.uniform(0.0, s_line + 8.0, size=count))
        kept: list[float] = []
        for s in positions[::-1]:  # front to back: keep a safe spacing
            if not kept or kept[-1] - s > 12.0:
                kept.append(float(s))
        for k, s in enumerate(kept):
            is_sdc = lane is sdc_lane and k == len(kept) - 1
            if is_sdc:  # the last of its queue, early on its lane: it stays on the map for the whole scene
                s = float(np.clip(s, EXTEND_IN, EXTEND_IN + 30.0))
            agents.append(_vehicle(rng, net, route_for(lane.id), s, lane.speed_limit_mph, is_sdc))
    bike_lanes = [ln for ln in net.approach_lanes() if ln.is_bike and ln.exit]
    outer_lanes = [ln for ln in car_lanes if ln.index == net.arms[ln.arm].num_lanes - 1]
    for _ in range(int(rng.choice([0, 1, 1, 2, 3]))):
        pool = bike_lanes if bike_lanes and rng.random() < 0.8 else outer_lanes
        lane = pool[int(rng.integers(len(pool)))]
        arm = net.arms[lane.arm]
        s = float(rng.uniform(EXTEND_IN - 10.0, EXTEND_IN + arm.length - net.s_stop))
        # without a bike lane a cyclist rides at the kerb side of the outer lane
        offset = 0.0 if lane.is_bike else 0.5 * arm.lane_width - 0.6
        agents.append(_cyclist(rng, net, route_for(lane.id, offset), s))
    return Traffic(_drop_overlaps(agents), bias)


def _control(net: RoadNetwork, arm: int) -> tuple[int, int]:
    if net.control == "signal":
        return CONTROL_SIGNAL, net.arms[arm].road
    if arm in net.stop_controlled_arms:
        return CONTROL_STOP, 0
    return CONTROL_NONE, 0


def _vehicle(rng, net, route: Route, s: float, limit_mph: float, is_sdc: bool) -> AgentSpec:
    big = rng.random() < 0.08
    length = rng.uniform(8.0, 12.0) if big else rng.uniform(4.2, 5.3)
    width = rng.uniform(2.4, 2.6) if big else rng.uniform(1.8, 2.1)
    height = rng.uniform(2.8, 3.4) if big else rng.uniform(1.4, 1.9)
    control, road = _control(net, route.arm)
    v_des = limit_mph * MPH * rng.uniform(0.8, 1.1)
    turn_priority = TURN_PRIORITY[route.turn]
    return AgentSpec("vehicle", route, s, v_des * rng.uniform(0.6, 1.0), v_des, rng.uniform(1.4, 2.6),
                     rng.uniform(2.0, 3.0), rng.uniform(1.0, 1.8), rng.uniform(1.5, 3.0), length, width,
                     height, control, road, rng.random(), rng.uniform(*STOP_WAIT_RANGE["vehicle"]),
                     turn_priority + rng.random(), is_sdc)


def _cyclist(rng, net, route: Route, s: float) -> AgentSpec:
    control, road = _control(net, route.arm)
    v_des = rng.uniform(3.5, 7.0)
    return AgentSpec("cyclist", route, s, v_des * rng.uniform(0.7, 1.0), v_des, rng.uniform(0.8, 1.5),
                     rng.uniform(1.5, 2.5), rng.uniform(0.8, 1.5), rng.uniform(1.0, 2.0),
                     rng.uniform(1.6, 2.0), rng.uniform(0.6, 0.9), rng.uniform(1.5, 1.9), control, road,
                     rng.random(), rng.uniform(*STOP_WAIT_RANGE["cyclist"]), 1.5 + rng.random())


def _drop_overlaps(agents: list[AgentSpec]) -> list[AgentSpec]:
    """Remove agents whose spawn point lies on top of an earlier one (different routes can overlap)."""
    kept: list[AgentSpec] = []
    pts: list[tuple[float, float]] = []
    for ag in sorted(agents, key=lambda a: not a.is_sdc):
        x, y = (float(c) for c in ag.route.path[int(ag.s0 / PATH_SPACING)])
        if all(math.hypot(x - qx, y - qy) > 7.0 for qx, qy in pts):
            kept.append(ag)
            pts.append((x, y))
    return kept


def free_road_accel(v: np.ndarray, v0: np.ndarray, a_max: np.ndarray) -> np.ndarray:
    """IDM free-road term, with a bounded slow-down when above the desired speed."""
    v0 = np.maximum(v0, 0.1)
    below = a_max * (1.0 - (v / v0) ** 4)
    above = -np.clip(1.5 * (v - v0), 0.0, 4.0)
    return np.where(v <= v0, below, above)


def idm_interaction(v: np.ndarray, dv: np.ndarray, gap: np.ndarray, a_max: np.ndarray, b: np.ndarray,
                    headway: np.ndarray, min_gap: np.ndarray) -> np.ndarray:
    """IDM interaction term (s*/gap)^2 for an obstacle at `gap` closing at `dv`."""
    s_star = min_gap + np.maximum(0.0, v * headway + v * dv / (2.0 * np.sqrt(a_max * b)))
    return (s_star / np.maximum(gap, 0.1)) ** 2


def yellow_go_probability(v: np.ndarray, gap: np.ndarray) -> np.ndarray:
    """Chance of driving on at yellow: certain when stopping needs > 4 m/s^2, never below 1.5."""
    need = v**2 / (2.0 * np.maximum(gap, 0.5))
    return np.clip((need - 1.5) / 2.5, 0.0, 1.0)
