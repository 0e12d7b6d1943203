"""The choices of a synthetic scene that its 1.1 s history cannot reveal, and how to re-draw them.

Hidden draws (everything else the generator drew, it keeps: driver parameters, sizes, spawn points,
signal plan, parked cars, pedestrian walks and speeds, the per-scene turn bias):

- **turn** (`connector`, vehicles and cyclists): re-drawn from the scene's turn bias over the
  lane's connectors whose history would be the one recorded. That set is found by simulating the
  history once per alternative (`turn_options`): an agent already steering into its connector,
  slowing for its curve or yielding by its turn's priority keeps its turn.
- **yellow-light choice** (`yellow_u`, the driver's go threshold): re-drawn U(0, 1) unless the
  agent already took a yellow decision (the next yellow of its road is more than 20 s away).
- **stop-sign wait** (`stop_wait`): re-drawn from its prior truncated to more than the time the
  agent has already waited, unless the sign is already served.
- **pedestrian at a corner**: whether it crosses there and how long it waits first (it reaches the
  corner after the current step); a pedestrian waiting at a crosswalk gets its remaining wait
  re-drawn (uniform prior, truncated to the wait already seen, including the next step that the
  recorded current velocity, a central difference, depends on).
- **standing pedestrians' jitter** after that next step.
- **measurement noise** of the future is not sampled: the oracle predicts its mean (see `oracle`).

The re-drawn choices leave the recorded history unchanged; `check_history` verifies it for
every joint sample (exact for single changes, and samples that fail are drawn again).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from data_prep.synth.behaviour import (
    STOP_WAIT_RANGE,
    TURN_PRIORITY,
    Route,
    build_route,
    connector_probabilities,
)
from data_prep.synth.generate import CURRENT_INDEX, WARMUP, SceneWorld
from data_prep.synth.pedestrians import PedestrianPlan, move_pedestrians
from data_prep.synth.traffic_sim import SimScene, simulate

HISTORY_TOL = 1e-6  # m: positions of a history that differ by more make it a different history
RATE_TOL = 1e-4  # m/s and rad: the same for velocities and headings (a pedestrian's is a central difference)
CURRENT = WARMUP + CURRENT_INDEX  # simulated step of the current time
MAX_ROUNDS = 20  # re-draws of a joint sample whose history differs, before its turns fall back to the scene's own
WAITING_MAX = 12.0  # s, prior of a waiting pedestrian's wait: U(0, 12) (see pedestrians.draw_pedestrians)


@dataclass
class HiddenDraws:
    """One joint value of every hidden choice of a scene."""

    connectors: list[int]  # per vehicle/cyclist
    yellow_u: np.ndarray  # [V]
    stop_wait: np.ndarray  # [V]
    ped_plans: list[PedestrianPlan]


class RouteCache:
    """Routes of a network by (approach lane, connector, offset), built once."""

    def __init__(self, world: SceneWorld) -> None:
        self.net = world.net
        self.routes: dict[tuple[int, int, float], Route] = {}
        for ag in world.sim.agents:
            r = ag.route
            self.routes[(r.approach_id, r.connector_id, r.offset)] = r

    def get(self, route: Route, connector: int) -> Route:
        """The route from `route`'s approach lane (same offset) through `connector`."""
        key = (route.approach_id, connector, route.offset)
        if key not in self.routes:
            self.routes[key] = build_route(self.net, route.approach_id, connector, route.offset)
        return self.routes[key]


def own_draws(world: SceneWorld) -> HiddenDraws:
    """The scene's own values of the hidden choices."""
    agents = world.sim.agents
    return HiddenDraws([a.route.connector_id for a in agents], np.array([a.yellow_u for a in agents]),
                       np.array([a.stop_wait for a in agents]), list(world.ped_plans))


def scene_with(world: SceneWorld, draws: HiddenDraws, routes: RouteCache) -> SimScene:
    """The scene's simulator inputs with these choices (a vehicle's priority follows its turn)."""
    agents = []
    for j, ag in enumerate(world.sim.agents):
        route, priority = ag.route, ag.priority
        if draws.connectors[j] != ag.route.connector_id:
            route = routes.get(ag.route, draws.connectors[j])
            if ag.kind == "vehicle":
                priority = ag.priority - TURN_PRIORITY[ag.route.turn] + TURN_PRIORITY[route.turn]
        agents.append(replace(ag, route=route, priority=priority, yellow_u=float(draws.yellow_u[j]),
                              stop_wait=float(draws.stop_wait[j])))
    same_peds = all(a is b for a, b in zip(draws.ped_plans, world.ped_plans, strict=True))
    peds = world.sim.pedestrians if same_peds else move_pedestrians(world.net, draws.ped_plans, world.times)
    return SimScene(agents, peds, world.sim.signal)


def check_history(world: SceneWorld, scenes: list[SimScene]) -> np.ndarray:
    """[len(scenes)] bool: the scene's recorded history (every agent and pedestrian, steps 0..10) is unchanged."""
    if not scenes:
        return np.zeros(0, dtype=bool)
    hist = slice(WARMUP, CURRENT + 1)
    base = world.result
    out = np.ones(len(scenes), dtype=bool)
    for i, (sc, res) in enumerate(zip(scenes, simulate(scenes, len(world.times), WARMUP, stop=CURRENT + 1),
                                      strict=True)):
        diffs = [(res.xy[:, hist] - base.xy[:, hist], HISTORY_TOL),
                 (res.velocity[:, hist] - base.velocity[:, hist], RATE_TOL),
                 (res.heading[:, hist] - base.heading[:, hist], RATE_TOL)]
        p, q = sc.pedestrians, world.sim.pedestrians
        if p is not q:
            diffs += [(p.xy[:, hist] - q.xy[:, hist], HISTORY_TOL), (p.velocity[:, hist] - q.velocity[:, hist], RATE_TOL),
                      (p.heading[:, hist] - q.heading[:, hist], RATE_TOL)]
            out[i] &= bool(np.array_equal(p.valid[:, hist], q.valid[:, hist]))
        out[i] &= all(float(np.abs(d).max(initial=0.0)) <= tol for d, tol in diffs)
    return out


def turn_options(world: SceneWorld, routes: RouteCache) -> list[tuple[list[int], np.ndarray]]:
    """Per vehicle/cyclist: the connectors its recorded history allows and their chances (turn bias, renormalised)."""
    agents = world.sim.agents
    base = own_draws(world)
    candidates: list[tuple[int, int]] = []
    scenes: list[SimScene] = []
    all_options = []
    for j, ag in enumerate(agents):
        ids, p = connector_probabilities(world.net, ag.route.approach_id, world.bias)
        all_options.append((ids, p))
        for cid in ids:
            if cid != ag.route.connector_id:
                conns = list(base.connectors)
                conns[j] = cid
                candidates.append((j, cid))
                scenes.append(scene_with(world, replace(base, connectors=conns), routes))
    ok = dict(zip(candidates, check_history(world, scenes).tolist(), strict=True))
    out = []
    for j, (ids, p) in enumerate(all_options):
        keep = [k for k, cid in enumerate(ids) if cid == agents[j].route.connector_id or ok[(j, cid)]]
        w = p[keep]
        out.append(([ids[k] for k in keep], w / w.sum()))
    return out


def _redraw_pedestrian(pl: PedestrianPlan, rng: np.random.Generator, times: np.ndarray) -> PedestrianPlan:
    seen = float(times[CURRENT + 1] - times[0])  # the recorded current velocity looks one step ahead
    if pl.has_corner and pl.kind == "corner":
        crosses = bool(rng.random() < 0.5)
        wait = (rng.uniform(0.0, 3.0) if rng.random() < 0.6 else 0.0) if crosses else 0.0
        return replace(pl, crosses=crosses, wait=wait)
    if pl.has_corner and pl.kind == "waiting" and pl.wait >= seen:
        return replace(pl, wait=float(rng.uniform(seen, WAITING_MAX)))
    if pl.jitter is not None:
        jitter = pl.jitter.copy()
        jitter[CURRENT + 2:] = rng.normal(0.0, 0.01, size=jitter[CURRENT + 2:].shape)
        return replace(pl, jitter=jitter)
    return pl


def draw(world: SceneWorld, options: list[tuple[list[int], np.ndarray]], rng: np.random.Generator,
         only: set[int] | None = None) -> HiddenDraws:
    """One joint sample of the hidden choices; `only`: re-draw just these objects (agents 0..V-1, then pedestrians)."""
    agents = world.sim.agents
    state = world.result.state
    own = own_draws(world)
    conns, yellow, wait = list(own.connectors), own.yellow_u.copy(), own.stop_wait.copy()
    for j, ag in enumerate(agents):
        if only is not None and j not in only:
            continue
        ids, p = options[j]
        if len(ids) > 1:
            conns[j] = ids[int(rng.choice(len(ids), p=p))]
        if not state.yellow_seen[0, j]:
            yellow[j] = rng.random()
        if not state.released[0, j]:
            lo, hi = STOP_WAIT_RANGE[ag.kind]
            wait[j] = rng.uniform(max(lo, float(state.stopped_for[0, j])), hi)
    plans = []
    for k, pl in enumerate(own.ped_plans):
        redo = only is None or len(agents) + k in only
        plans.append(_redraw_pedestrian(pl, rng, world.times) if redo else pl)
    return HiddenDraws(conns, yellow, wait, plans)


def sample(world: SceneWorld, samples: int, rng: np.random.Generator, only: set[int] | None = None,
           routes: RouteCache | None = None) -> tuple[list[HiddenDraws], dict[str, int]]:
    """`samples` joint draws whose history is the recorded one (rejection), and counts of what was rejected."""
    routes = routes or RouteCache(world)
    options = turn_options(world, routes)
    draws = [draw(world, options, rng, only) for _ in range(samples)]
    pending = list(range(samples))
    stats = {"rejected": 0, "fallback": 0}
    for _ in range(MAX_ROUNDS):
        ok = check_history(world, [scene_with(world, draws[m], routes) for m in pending])
        bad = [m for m, good in zip(pending, ok.tolist(), strict=True) if not good]
        stats["rejected"] += len(bad)
        for m in bad:
            draws[m] = draw(world, options, rng, only)
        pending = bad
        if not pending:
            break
    own = own_draws(world)
    for m in pending:  # still inconsistent: keep this sample's other choices, the scene's own turns
        draws[m] = replace(draws[m], connectors=list(own.connectors))
        stats["fallback"] += 1
    return draws, stats
