"""Synthetic road network: one 4-way or T intersection of multi-lane roads, in a local frame.

Every arm leaves the intersection centre along `u = (cos theta, sin theta)`; `n` is `u` turned
left. Traffic drives on the right: inbound lanes (towards the centre) lie on the `+n` side,
outbound lanes on the `-n` side, the solid double yellow centre line at offset 0.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from data_prep.proto import map_pb2
from data_prep.synth.geometry import bezier, corner, resample, unit, wrap_angle

LaneType = map_pb2.LaneCenter.LaneType
RoadLineType = map_pb2.RoadLine.RoadLineType
RoadEdgeType = map_pb2.RoadEdge.RoadEdgeType

TURNS = ("left", "straight", "right")
MPH = 0.44704  # m/s per mph

CROSSWALK_WIDTH = 3.5
CROSSWALK_GAP = 0.5  # between the box edge (s = R) and the crosswalk
STOP_LINE_GAP = 1.0  # between the crosswalk and the stop line
PARKING_OFFSET = 1.2  # parked cars: centre this far outside the road edge
SIDEWALK_OFFSET = 3.2  # sidewalk centre line beyond the road edge (past the parking strip)


@dataclass
class Lane:
    """One lane centre (approach, exit or connector inside the intersection)."""

    id: int
    polyline: np.ndarray  # [n, 2] local frame
    kind: str  # "approach" | "exit" | "connector"
    arm: int  # approach/exit: its arm; connector: the arm it comes from
    index: int  # 0 = next to the centre line; bike lane = number of car lanes
    is_bike: bool
    speed_limit_mph: float
    turn: str | None = None  # connectors only
    to_arm: int = -1  # connectors only
    entry: list[int] = field(default_factory=list)
    exit: list[int] = field(default_factory=list)

    @property
    def lane_type(self) -> int:
        """WOMD LaneCenter.LaneType of this lane."""
        return LaneType.TYPE_BIKE_LANE if self.is_bike else LaneType.TYPE_SURFACE_STREET


@dataclass
class Arm:
    """One road leaving the intersection."""

    theta: float
    num_lanes: int  # car lanes per direction
    lane_width: float
    bike: bool
    length: float  # s of the far end of the arm
    speed_limit_mph: float
    road: int  # arms on the same road share a signal phase

    @property
    def u(self) -> np.ndarray:
        """Outward direction."""
        return unit(self.theta)

    @property
    def n(self) -> np.ndarray:
        """Left normal of the outward direction."""
        return unit(self.theta + np.pi / 2)

    @property
    def half_width(self) -> float:
        """Centre line to road edge."""
        return self.num_lanes * self.lane_width + (1.8 if self.bike else 0.0)

    def point(self, s: np.ndarray | float, offset: np.ndarray | float) -> np.ndarray:
        """Local-frame point at distance s from the centre and lateral offset (along n)."""
        s = np.asarray(s, dtype=np.float64)[..., None]
        offset = np.asarray(offset, dtype=np.float64)[..., None]
        return s * self.u + offset * self.n

    def lane_offset(self, index: int, inbound: bool) -> float:
        """Lateral offset of a car lane (index < num_lanes) or the bike lane (index == num_lanes)."""
        if index < self.num_lanes:
            o = (index + 0.5) * self.lane_width
        else:
            o = self.num_lanes * self.lane_width + 0.9
        return o if inbound else -o


@dataclass
class RoadNetwork:
    """Lanes, lines, edges, crosswalks and controls of one synthetic intersection (local frame)."""

    arms: list[Arm]
    box: float  # R: half size of the intersection box
    control: str  # "signal" | "stop_all" | "stop_minor"
    lanes: dict[int, Lane]
    road_lines: list[tuple[int, np.ndarray]]
    road_edges: list[tuple[int, np.ndarray]]
    crosswalks: list[tuple[int, np.ndarray]]  # (arm, [4, 2] polygon)
    stop_signs: list[tuple[int, np.ndarray, list[int]]]  # (id, position [2], controlled lanes)
    stop_controlled_arms: set[int]
    sidewalk_corners: list[tuple[int, int, np.ndarray]]  # (arm a on +n side, arm b on -n side, path)

    @property
    def s_stop(self) -> float:
        """Distance of every stop line from the centre."""
        return self.box + CROSSWALK_GAP + CROSSWALK_WIDTH + STOP_LINE_GAP

    @property
    def s_crosswalk(self) -> float:
        """Distance of the crosswalk centre line from the centre."""
        return self.box + CROSSWALK_GAP + CROSSWALK_WIDTH / 2

    def approach_lanes(self, arm: int | None = None) -> list[Lane]:
        """Inbound lanes (optionally of one arm)."""
        return [ln for ln in self.lanes.values() if ln.kind == "approach" and (arm is None or ln.arm == arm)]

    def connectors_from(self, lane_id: int) -> list[Lane]:
        """Connector lanes leaving an approach lane."""
        return [self.lanes[i] for i in self.lanes[lane_id].exit]


def turn_class(theta_from: float, theta_to: float) -> str:
    """Turn from arm theta_from (inbound) to arm theta_to (outbound)."""
    d = float(wrap_angle(theta_to - (theta_from + np.pi)))
    if abs(d) < np.pi / 4:
        return "straight"
    return "left" if d > 0 else "right"


def allowed_turns(num_lanes: int, index: int, is_bike: bool, available: set[str]) -> list[str]:
    """Turns a lane may take: inner lane left, outer lane right, single lane all, bikes straight/right."""
    if is_bike:
        wanted = {"straight", "right"}
    elif num_lanes == 1:
        wanted = set(TURNS)
    else:
        wanted = {"straight"}
        if index == 0:
            wanted.add("left")
        if index == num_lanes - 1:
            wanted.add("right")
    out = [t for t in TURNS if t in wanted and t in available]
    if not out and not is_bike:
        # T stem with several lanes: every lane still needs somewhere to go
        out = ["left"] if index < num_lanes / 2 and "left" in available else [t for t in TURNS if t in available][-1:]
    return out


def build_network(rng: np.random.Generator, next_id) -> RoadNetwork:
    """Draw one intersection: arm layout, lane counts, control, and every map element."""
    four_way = rng.random() < 0.6
    if four_way:
        thetas = [k * np.pi / 2 + rng.uniform(-0.12, 0.12) for k in range(4)]
        roads = [0, 1, 0, 1]
        control = "signal" if rng.random() < 0.65 else "stop_all"
    else:
        thetas = [rng.uniform(-0.05, 0.05), np.pi / 2 + rng.uniform(-0.2, 0.2), np.pi + rng.uniform(-0.05, 0.05)]
        roads = [0, 1, 0]
        control = "signal" if rng.random() < 0.3 else "stop_minor"
    road_lanes = [int(rng.choice([1, 2, 3], p=[0.35, 0.5, 0.15])) for _ in range(2)]
    if not four_way:
        road_lanes[1] = min(road_lanes[1], 2)
    road_width = [rng.uniform(3.3, 3.9) for _ in range(2)]
    road_bike = [bool(rng.random() < 0.3) for _ in range(2)]
    road_speed = [float(rng.choice([25.0, 30.0, 35.0, 40.0])) for _ in range(2)]
    arms = [
        Arm(
            theta=float(th),
            num_lanes=road_lanes[r],
            lane_width=road_width[r],
            bike=road_bike[r],
            length=float(rng.uniform(75.0, 105.0)),
            speed_limit_mph=road_speed[r],
            road=r,
        )
        for th, r in zip(thetas, roads, strict=True)
    ]
    box = max(a.half_width for a in arms) + rng.uniform(3.0, 6.0)
    net = RoadNetwork(arms, box, control, {}, [], [], [], [], set(), [])
    _add_lanes(net, next_id)
    _add_lines_and_edges(net)
    _add_crosswalks_and_signs(net, rng, next_id)
    return net


def _add_lanes(net: RoadNetwork, next_id) -> None:
    s_stop = net.s_stop
    for a, arm in enumerate(net.arms):
        for idx in range(arm.num_lanes + (1 if arm.bike else 0)):
            bike = idx == arm.num_lanes
            for inbound in (True, False):
                off = arm.lane_offset(idx, inbound)
                ends = arm.point([arm.length, s_stop], [off, off]) if inbound else arm.point([s_stop, arm.length], [off, off])
                lane = Lane(next_id(), resample(ends), "approach" if inbound else "exit", a, idx, bike, arm.speed_limit_mph)
                net.lanes[lane.id] = lane
    exits = {(ln.arm, ln.index): ln for ln in net.lanes.values() if ln.kind == "exit"}
    for src in list(net.approach_lanes()):
        arm = net.arms[src.arm]
        targets = {}
        for b, other in enumerate(net.arms):
            if b != src.arm:
                targets[turn_class(arm.theta, other.theta)] = b
        for turn in allowed_turns(arm.num_lanes, src.index, src.is_bike, set(targets)):
            b = targets[turn]
            other = net.arms[b]
            if src.is_bike:
                if not other.bike:
                    continue
                j = other.num_lanes
            elif turn == "straight":
                j = min(src.index, other.num_lanes - 1)
            elif turn == "left":
                j = 0
            else:
                j = other.num_lanes - 1
            dst = exits[(b, j)]
            p0, p3 = src.polyline[-1], dst.polyline[0]
            d0, d3 = -arm.u, other.u
            k = np.linalg.norm(p3 - p0) * (0.33 if turn == "straight" else 0.42)
            curve = bezier(p0, p0 + k * d0, p3 - k * d3, p3, n=96)
            conn = Lane(next_id(), resample(curve), "connector", src.arm, src.index, src.is_bike,
                        arm.speed_limit_mph, turn=turn, to_arm=b, entry=[src.id], exit=[dst.id])
            net.lanes[conn.id] = conn
            src.exit.append(conn.id)
            dst.entry.append(conn.id)


def _add_lines_and_edges(net: RoadNetwork) -> None:
    s_stop = net.s_stop
    for arm in net.arms:
        s = [s_stop, arm.length]
        net.road_lines.append((RoadLineType.TYPE_SOLID_DOUBLE_YELLOW, resample(arm.point(s, [0.0, 0.0]))))
        for side in (1.0, -1.0):
            for k in range(1, arm.num_lanes):
                o = side * k * arm.lane_width
                net.road_lines.append((RoadLineType.TYPE_BROKEN_SINGLE_WHITE, resample(arm.point(s, [o, o]))))
            if arm.bike:
                o = side * arm.num_lanes * arm.lane_width
                net.road_lines.append((RoadLineType.TYPE_SOLID_SINGLE_WHITE, resample(arm.point(s, [o, o]))))
    # one road edge per corner: along arm a (+n side) inwards, round the corner, out along arm b (-n side)
    order = np.argsort([a.theta % (2 * np.pi) for a in net.arms])
    for k in range(len(order)):
        a, b = int(order[k]), int(order[(k + 1) % len(order)])
        arm_a, arm_b = net.arms[a], net.arms[b]
        edge = _around_corner(net, arm_a, arm_b, arm_a.half_width, arm_b.half_width, net.box)
        net.road_edges.append((RoadEdgeType.TYPE_ROAD_EDGE_BOUNDARY, resample(edge)))
        walk = _around_corner(net, arm_a, arm_b, arm_a.half_width + SIDEWALK_OFFSET, arm_b.half_width + SIDEWALK_OFFSET,
                              net.s_crosswalk)
        net.sidewalk_corners.append((a, b, resample(walk)))


def _around_corner(net: RoadNetwork, arm_a: Arm, arm_b: Arm, off_a: float, off_b: float, s_in: float) -> np.ndarray:
    inward = arm_a.point(np.array([arm_a.length, s_in]), np.array([off_a, off_a]))
    outward = arm_b.point(np.array([s_in, arm_b.length]), np.array([-off_b, -off_b]))
    bend = corner(inward[-1], -arm_a.u, outward[0], arm_b.u)
    return np.concatenate([inward[:1], bend, outward[1:]])


def _add_crosswalks_and_signs(net: RoadNetwork, rng: np.random.Generator, next_id) -> None:
    s0 = net.box + CROSSWALK_GAP
    s1 = s0 + CROSSWALK_WIDTH
    for a, arm in enumerate(net.arms):
        if rng.random() < 0.85:
            hw = arm.half_width
            poly = arm.point(np.array([s0, s1, s1, s0]), np.array([-hw, -hw, hw, hw]))
            net.crosswalks.append((a, poly))
    if net.control == "stop_all":
        controlled = set(range(len(net.arms)))
    elif net.control == "stop_minor":
        controlled = {a for a, arm in enumerate(net.arms) if arm.road == 1}
    else:
        controlled = set()
    net.stop_controlled_arms = controlled
    for a in sorted(controlled):
        arm = net.arms[a]
        pos = arm.point(net.s_stop, arm.half_width + 0.6)
        net.stop_signs.append((next_id(), pos, [ln.id for ln in net.approach_lanes(a)]))
