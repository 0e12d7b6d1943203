"""Pedestrians on sidewalks and crosswalks: walking, waiting at corners, crossing.

A pedestrian walking towards a corner at the current time may cross there (after a random
wait) or carry on round the corner: the choice is drawn independently of the walk so far.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from data_prep.synth.geometry import resample
from data_prep.synth.road_network import SIDEWALK_OFFSET, RoadNetwork

EXTEND = 40.0  # metres of straight walkway beyond each end of a path (outside the map: invalid)


@dataclass
class PedestrianTracks:
    """Trajectories of a scene's pedestrians over the simulated steps (local frame)."""

    xy: np.ndarray  # [P, T, 2]
    heading: np.ndarray  # [P, T]
    velocity: np.ndarray  # [P, T, 2]
    valid: np.ndarray  # [P, T] bool
    size: np.ndarray  # [P, 3] length, width, height


def _extend(path: np.ndarray) -> tuple[np.ndarray, float, float]:
    d0 = path[1] - path[0]
    d1 = path[-1] - path[-2]
    d0, d1 = d0 / np.linalg.norm(d0), d1 / np.linalg.norm(d1)
    full = resample(np.concatenate([[path[0] - EXTEND * d0], path, [path[-1] + EXTEND * d1]]))
    inner = float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())
    return full, EXTEND, EXTEND + inner


def _arc(path: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])


def _routes(net: RoadNetwork) -> list[tuple[np.ndarray, float | None, np.ndarray | None]]:
    """(corner path, arc length of its crosswalk point or None, crossing continuation or None)."""
    crossings = {a: poly for a, poly in net.crosswalks}
    out = []
    for a, _b, path in net.sidewalk_corners:
        arm = net.arms[a]
        off = arm.half_width + SIDEWALK_OFFSET
        p_cross = arm.point(net.s_crosswalk, off)
        i = int(np.argmin(np.linalg.norm(path - p_cross, axis=1)))
        s_cross = float(_arc(path)[i])
        cont = None
        if a in crossings:
            far = arm.point(np.array([net.s_crosswalk, net.s_crosswalk, arm.length]), np.array([off, -off, -off]))
            cont = resample(far)
        out.append((path, s_cross if cont is not None else None, cont))
    return out


@dataclass
class PedestrianPlan:
    """One pedestrian's draws: which walk, its speed, when and whether it crosses, its standing jitter."""

    route: int  # index into `walk_routes(net)`
    kind: str  # "corner" | "waiting" | "standing" | "sidewalk"
    speed: float
    crosses: bool  # takes the crosswalk at the corner (corner and waiting kinds)
    reverse: bool  # sidewalk/standing: walks the corner path backwards
    arrive: float  # s: corner and waiting kinds reach the corner at this time
    wait: float  # s: waits this long at the corner before going on
    s_start: float | None  # sidewalk/standing: start position along the extended path
    jitter: np.ndarray | None  # [T, 2] standing pedestrians' random-walk increments
    heading0: float | None  # standing pedestrians' heading
    size: np.ndarray  # [3] length, width, height

    @property
    def has_corner(self) -> bool:
        """Walks to a corner with a crosswalk (cross-or-not and the wait are choices made there)."""
        return self.kind in ("corner", "waiting") and self.s_start is None


def walk_routes(net: RoadNetwork) -> list[tuple[np.ndarray, float | None, np.ndarray | None]]:
    """The network's corner walks: (corner path, arc length of its crosswalk point or None, crossing or None)."""
    return _routes(net)


def draw_pedestrians(rng: np.random.Generator, net: RoadNetwork, times: np.ndarray) -> list[PedestrianPlan]:
    """Draw this scene's pedestrians (count, walks, speeds, choices) in the generator's draw order."""
    routes = _routes(net)
    count = int(rng.poisson(6.0)) + 1
    plans = []
    for _ in range(count):
        r = int(rng.integers(len(routes)))
        _path, s_cross, _cont = routes[r]
        speed = rng.uniform(0.9, 1.7)
        crosses, reverse, arrive, wait, s_start = False, False, float(times[0]), 0.0, None
        kind = str(rng.choice(["corner", "waiting", "standing", "sidewalk"], p=[0.45, 0.2, 0.1, 0.25]))
        if kind in ("corner", "waiting") and s_cross is not None:
            crosses = kind == "waiting" or rng.random() < 0.5
            if crosses:
                wait = rng.uniform(0.0, 3.0) if rng.random() < 0.6 else 0.0
            if kind == "waiting":
                wait = rng.uniform(0.0, 12.0)
                arrive = float(times[0])
            else:
                arrive = 1.0 + rng.uniform(0.3, 5.0)  # reaches the corner in the future
        else:
            reverse = bool(rng.random() < 0.5)
            path = _path[::-1].copy() if reverse else _path
            _full, lo, hi = _extend(path)
            s_start = rng.uniform(lo, hi)
            if kind == "standing":
                speed = 0.0
        jitter = rng.normal(0.0, 0.01, size=(len(times), 2)) if speed == 0.0 else None
        heading0 = None if speed > 0 else rng.uniform(-np.pi, np.pi)
        size = np.array([rng.uniform(0.5, 0.9), rng.uniform(0.5, 0.9), rng.uniform(1.5, 1.9)])
        plans.append(PedestrianPlan(r, kind, speed, bool(crosses), reverse, arrive, wait, s_start, jitter, heading0,
                                    size))
    return plans


def move_pedestrians(net: RoadNetwork, plans: list[PedestrianPlan], times: np.ndarray) -> PedestrianTracks:
    """Trajectories of planned pedestrians at the given times (s; 0 = first recorded step)."""
    routes = _routes(net)
    xs, hs, vs, oks, sizes = [], [], [], [], []
    for pl in plans:
        path, s_cross, cont = routes[pl.route]
        speed = pl.speed
        wait_at = None
        if pl.has_corner:
            if pl.crosses:
                path = np.concatenate([path[: int(np.searchsorted(_arc(path), s_cross)) + 1], cont[1:]])
            full, lo, hi = _extend(path)
            s_corner = lo + s_cross
            s_start = s_corner - speed * (pl.arrive - times[0])
            wait_at = s_corner
        else:
            if pl.reverse:
                path = path[::-1].copy()
            full, lo, hi = _extend(path)
            s_start = pl.s_start
        arc = _arc(full)
        t = times - times[0]
        if wait_at is None:
            s = s_start + speed * t
        else:
            t_reach = (wait_at - s_start) / max(speed, 1e-6)
            s = s_start + speed * np.minimum(t, t_reach) + speed * np.maximum(0.0, t - t_reach - pl.wait)
        s = np.clip(s, 0.0, arc[-1])
        xy = np.stack([np.interp(s, arc, full[:, 0]), np.interp(s, arc, full[:, 1])], axis=1)
        if speed == 0.0:
            xy = xy + np.cumsum(pl.jitter, axis=0) * 0.2
        vel = np.gradient(xy, times, axis=0)
        moving = np.hypot(vel[:, 0], vel[:, 1]) > 0.2
        d = full[1] - full[0]
        h_move = np.arctan2(vel[:, 1], vel[:, 0])
        last = np.maximum.accumulate(np.where(moving, np.arange(len(t)), -1))
        start_heading = np.arctan2(d[1], d[0]) if speed > 0 else pl.heading0
        heading = np.where(last >= 0, h_move[np.maximum(last, 0)], start_heading)
        xs.append(xy)
        hs.append(heading)
        vs.append(vel)
        oks.append((s >= lo) & (s <= hi))
        sizes.append(pl.size)
    return PedestrianTracks(np.array(xs), np.array(hs), np.array(vs), np.array(oks), np.array(sizes))


def simulate_pedestrians(rng: np.random.Generator, net: RoadNetwork, times: np.ndarray) -> PedestrianTracks:
    """Draw and move this scene's pedestrians at the given times (s; 0 = first recorded step)."""
    return move_pedestrians(net, draw_pedestrians(rng, net, times), times)
