"""Lock-step simulation of the vehicles and cyclists of a batch of scenes (numpy, [S, V] arrays).

Each step: desired speed from the path's curve-speed profile, IDM car following towards the
nearest obstacle ahead (vehicles, cyclists, pedestrians) and towards the stop line when a red
light, a stop-at-yellow choice or an unserved stop sign holds the agent; then pure-pursuit
steering and a kinematic bicycle step along the agent's route.

The steps are named functions: `pack` (scene inputs -> `SimArrays`), `initial_state`, `step`
(`_free_accel`, `_interaction`, `_stop_line`, `_integrate`) and `run`; `simulate` chains them from
step 0, `simulate_from` continues a captured `SimState` (the oracle's re-simulation).
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import numpy as np

from data_prep.synth.behaviour import (
    CONTROL_SIGNAL,
    CONTROL_STOP,
    AgentSpec,
    free_road_accel,
    idm_interaction,
    yellow_go_probability,
)
from data_prep.synth.kinematics import (
    PATH_SPACING,
    bicycle_step,
    path_sample,
    pure_pursuit,
)
from data_prep.synth.pedestrians import PedestrianTracks
from data_prep.synth.traffic_lights import CAUTION, GO, STOP

DT = 0.1
PROBE = 1.0 + 3.0 * np.arange(10)  # metres ahead of the front bumper where the path is checked for obstacles
FUTURE_START = 11  # first recorded step whose motion may depend on the turn taken


@dataclass
class SimScene:
    """Inputs of one scene."""

    agents: list[AgentSpec]
    pedestrians: PedestrianTracks
    signal: np.ndarray | None  # [T_sim, 2] states of the two roads, or None


@dataclass
class SimState:
    """Dynamic state of every agent at the start of one step: arrays [S, V] (xy, vel [S, V, 2])."""

    xy: np.ndarray
    heading: np.ndarray
    vel: np.ndarray
    v: np.ndarray
    s: np.ndarray  # arc length along the route
    decision: np.ndarray  # stop-or-go choice at yellow: -1 undecided, 0 stop, 1 go
    stopped_for: np.ndarray  # seconds stopped at a stop sign
    released: np.ndarray  # stop sign served (or never applicable)
    yellow_seen: np.ndarray  # a yellow decision was taken at some earlier step (the draw was used)

    def select(self, rows: np.ndarray | list[int] | slice, agents: int | None = None) -> SimState:
        """The state of scenes `rows` (first `agents` agents only when given)."""
        cut = slice(None) if agents is None else slice(0, agents)
        return SimState(**{f.name: getattr(self, f.name)[rows][:, cut].copy() for f in fields(self)})


@dataclass
class SimResult:
    """Simulated states of one scene's agents at every simulated step."""

    xy: np.ndarray  # [V, T_sim, 2]
    heading: np.ndarray  # [V, T_sim]
    velocity: np.ndarray  # [V, T_sim, 2]
    s: np.ndarray  # [V, T_sim] arc length along the route
    state: SimState | None = None  # [1, V] state at the start of the captured step, if asked


@dataclass
class SimArrays:
    """Per-agent parameters, paths, obstacles and signals of a batch, padded to [S, V] / [S, T, P]."""

    num_agents: list[int]
    path: np.ndarray  # [S, V, L, 2]
    path_heading: np.ndarray  # [S, V, L]
    vlim_full: np.ndarray  # [S, V, L]
    s_line: np.ndarray
    active: np.ndarray
    length: np.ndarray
    width: np.ndarray
    wheelbase: np.ndarray
    v_des: np.ndarray
    a_max: np.ndarray
    b_comf: np.ndarray
    headway: np.ndarray
    min_gap: np.ndarray
    control: np.ndarray
    road: np.ndarray
    yellow_u: np.ndarray
    stop_wait: np.ndarray
    priority: np.ndarray
    s0: np.ndarray
    v_init: np.ndarray
    ped_xy: np.ndarray  # [S, T, P, 2]
    ped_vel: np.ndarray
    ped_ok: np.ndarray
    obs_len: np.ndarray  # [S, V + P] obstacle lengths (agents, then pedestrians)
    obs_w: np.ndarray
    signal: np.ndarray  # [S, T, 2]

    @property
    def num_pts(self) -> int:
        """Points per path."""
        return self.path.shape[2]


def _stack(scenes: list[SimScene], fn, pad, dtype=np.float64) -> np.ndarray:
    vmax = max(len(sc.agents) for sc in scenes)
    out = np.full((len(scenes), vmax), pad, dtype=dtype)
    for i, sc in enumerate(scenes):
        for j, ag in enumerate(sc.agents):
            out[i, j] = fn(ag)
    return out


def pack(scenes: list[SimScene], num_steps: int) -> SimArrays:
    """Stack the scenes' agents (padded far away on dummy paths), pedestrians and signal plans."""
    S = len(scenes)
    V = max(len(sc.agents) for sc in scenes)
    P = max(sc.pedestrians.xy.shape[0] for sc in scenes)
    g = lambda name, pad=0.0: _stack(scenes, lambda a: getattr(a, name), pad)  # noqa: E731
    active = _stack(scenes, lambda a: True, False, bool)
    num_pts = scenes[0].agents[0].route.path.shape[0]
    path = np.zeros((S, V, num_pts, 2))
    path_heading = np.zeros((S, V, num_pts))
    vlim_full = np.ones((S, V, num_pts))
    s_line = np.full((S, V), 1e9)
    for i, sc in enumerate(scenes):
        for j, ag in enumerate(sc.agents):
            r = ag.route
            path[i, j], path_heading[i, j], s_line[i, j] = r.path, r.heading, r.s_line
            vlim_full[i, j] = r.vlim_full
        # padding agents sit far away on a dummy path
        path[i, len(sc.agents):] = 1e6 + np.arange(num_pts)[:, None] * PATH_SPACING * np.array([1.0, 0.0])
    is_bike = _stack(scenes, lambda a: a.kind == "cyclist", False, bool)
    length, width = g("length", 4.0), g("width", 2.0)

    # pedestrians as obstacles, padded
    ped_xy = np.full((S, num_steps, P, 2), 1e7)
    ped_vel = np.zeros((S, num_steps, P, 2))
    ped_ok = np.zeros((S, num_steps, P), dtype=bool)
    ped_size = np.ones((S, P, 2))
    signal = np.full((S, num_steps, 2), GO, dtype=np.int64)
    for i, sc in enumerate(scenes):
        n = sc.pedestrians.xy.shape[0]
        ped_xy[i, :, :n] = sc.pedestrians.xy.transpose(1, 0, 2)
        ped_vel[i, :, :n] = sc.pedestrians.velocity.transpose(1, 0, 2)
        ped_ok[i, :, :n] = sc.pedestrians.valid.T
        ped_size[i, :n] = sc.pedestrians.size[:, :2]
        if sc.signal is not None:
            signal[i] = sc.signal
    return SimArrays(
        num_agents=[len(sc.agents) for sc in scenes], path=path, path_heading=path_heading, vlim_full=vlim_full,
        s_line=s_line, active=active, length=length, width=width, wheelbase=np.where(is_bike, 0.65, 0.6) * length,
        v_des=g("v_des", 1.0), a_max=g("a_max", 1.0), b_comf=g("b_comf", 2.0), headway=g("headway", 1.0),
        min_gap=g("min_gap", 2.0), control=g("control", 0).astype(np.int64), road=g("road", 0).astype(np.int64),
        yellow_u=g("yellow_u", 0.5), stop_wait=g("stop_wait", 1.0), priority=g("priority", 0.0), s0=g("s0", 0.0),
        v_init=g("v_init", 0.0), ped_xy=ped_xy, ped_vel=ped_vel, ped_ok=ped_ok,
        obs_len=np.concatenate([length, ped_size[..., 0]], axis=1),
        obs_w=np.concatenate([width, ped_size[..., 1]], axis=1), signal=signal,
    )


def initial_state(arr: SimArrays) -> SimState:
    """Every agent at its spawn point and initial speed, undecided, no stop sign served yet."""
    s = arr.s0
    v = arr.v_init
    heading = path_sample(arr.path_heading, s)
    S, V = s.shape
    return SimState(
        xy=path_sample(arr.path, s), heading=heading, vel=np.stack([v * np.cos(heading), v * np.sin(heading)], axis=-1),
        v=v, s=s, decision=np.full((S, V), -1), stopped_for=np.zeros((S, V)),
        released=s + 0.5 * arr.length > arr.s_line, yellow_seen=np.zeros((S, V), dtype=bool),
    )


def _free_accel(arr: SimArrays, st: SimState, hidden: np.ndarray) -> np.ndarray:
    """IDM free-road acceleration towards min(desired speed, curve-speed limit)."""
    # (the approach lane itself is straight, so before the line no curve limits the speed)
    vlim = np.where(hidden, np.inf, path_sample(arr.vlim_full, st.s))
    return free_road_accel(st.v, np.minimum(arr.v_des, vlim), arr.a_max)


def _interaction(arr: SimArrays, st: SimState, t: int, hidden: np.ndarray) -> np.ndarray:
    """Largest IDM interaction term over the obstacles on each agent's own path ahead: [S, V]."""
    S, V = st.s.shape
    P = arr.ped_xy.shape[2]
    xy, vel, s, v = st.xy, st.vel, st.s, st.v
    length, num_pts = arr.length, arr.num_pts
    eye = np.eye(V, dtype=bool)[None]
    # obstacles on the agent's own path ahead (vehicles, cyclists, pedestrians)
    obs_xy = np.concatenate([xy, arr.ped_xy[:, t]], axis=1)  # [S, N, 2], N = V + P
    obs_vel = np.concatenate([vel, arr.ped_vel[:, t]], axis=1)
    obs_ok = np.concatenate([arr.active, arr.ped_ok[:, t]], axis=1)
    rel = obs_xy[:, None] - xy[:, :, None]  # [S, V, N, 2]
    reach = PROBE[-1] + 0.5 * length + 4.0
    cand = obs_ok[:, None] & (rel[..., 0] ** 2 + rel[..., 1] ** 2 < (reach**2)[..., None])
    cand[:, :, :V] &= ~eye
    si, vi, ni = np.nonzero(cand)  # only pairs within reach are probed
    ahead = s[si, vi, None] + 0.5 * length[si, vi, None] + PROBE  # [n, K]
    idx = np.clip(np.rint(ahead / PATH_SPACING).astype(np.int64), 0, num_pts - 1)
    probe = arr.path[si[:, None], vi[:, None], idx]  # [n, K, 2]
    d = probe - obs_xy[si, ni][:, None]
    radius = 0.5 * (arr.width[si, vi] + arr.obs_w[si, ni]) + 0.3
    hit = d[..., 0] ** 2 + d[..., 1] ** 2 < (radius**2)[:, None]
    # while the turn is hidden, conflicts beyond the stop line (on the chosen connector) are not seen
    hit &= ~hidden[si, vi, None] | (ahead <= arr.s_line[si, vi, None])
    first = hit.argmax(axis=1)
    conflict = np.zeros((S, V, V + P), dtype=bool)
    conflict[si, vi, ni] = hit.any(axis=1)
    mutual = conflict[:, :, :V] & conflict[:, :, :V].transpose(0, 2, 1)
    conflict[:, :, :V] &= ~(mutual & (arr.priority[..., None] > arr.priority[:, None, :]))
    keep = conflict[si, vi, ni]
    si, vi, ni, first = si[keep], vi[keep], ni[keep], first[keep]
    h_first = arr.path_heading[si, vi, idx[keep, first]]
    ov = obs_vel[si, ni]
    v_lead = ov[:, 0] * np.cos(h_first) + ov[:, 1] * np.sin(h_first)
    gap = PROBE[first] - 0.5 * arr.obs_len[si, ni] + 1.0
    vp = v[si, vi]
    pair = idm_interaction(vp, vp - v_lead, gap, arr.a_max[si, vi], arr.b_comf[si, vi], arr.headway[si, vi],
                           arr.min_gap[si, vi])
    inter_all = np.zeros((S, V, V + P))
    inter_all[si, vi, ni] = pair
    return inter_all.max(axis=-1)


def _stop_line(arr: SimArrays, st: SimState, t: int) -> tuple[np.ndarray, np.ndarray, SimState]:
    """Red light, stop-at-yellow or unserved stop sign: (hold [S, V], line deceleration, updated choices)."""
    v = st.v
    gap_line = arr.s_line - st.s - 0.5 * arr.length
    before = gap_line > -0.2
    state = np.take_along_axis(arr.signal[:, t], arr.road, axis=1)
    sig = (arr.control == CONTROL_SIGNAL) & arr.active
    decide = sig & before & (state == CAUTION) & (st.decision < 0)
    go = arr.yellow_u < yellow_go_probability(v, gap_line)
    decision = np.where(decide, go.astype(np.int64), st.decision)
    decision = np.where(sig & (state == GO), -1, decision)
    hold = sig & before & (((state == STOP) & (decision != 1)) | ((state == CAUTION) & (decision == 0)))
    stop_sign = (arr.control == CONTROL_STOP) & arr.active & ~st.released
    stopped_for = np.where(stop_sign & (v < 0.3) & (gap_line < 4.0), st.stopped_for + DT, st.stopped_for)
    released = st.released | (stopped_for >= arr.stop_wait) | (gap_line < -0.2)
    hold |= stop_sign & ~released
    # brake for the line like a driver who aims at it: constant deceleration once it needs 0.8 b_comf
    room = np.maximum(gap_line - 0.5 * arr.min_gap, 0.05)
    need = v * v / (2.0 * room)
    line_acc = np.where(room <= 0.05, -7.0, np.where(need > 0.8 * arr.b_comf, -1.1 * need, np.inf))
    st = replace(st, decision=decision, stopped_for=stopped_for, released=released,
                 yellow_seen=st.yellow_seen | decide)
    return hold, line_acc, st


def _integrate(arr: SimArrays, st: SimState, acc: np.ndarray, target: np.ndarray) -> SimState:
    """Speed update, pure-pursuit steering, bicycle step, then re-projection of s onto the path."""
    v = st.v
    v_new = np.maximum(v + acc * DT, 0.0)
    v_avg = 0.5 * (v + v_new)
    steer = pure_pursuit(st.xy, st.heading, target, arr.wheelbase, 0.6)
    xy, heading, vel = bicycle_step(st.xy, st.heading, v_avg, steer, arr.wheelbase, DT)
    vel = vel * (v_new / np.maximum(v_avg, 1e-9))[..., None]
    # progress along the path: advance, then project onto the local tangent
    s = st.s + v_avg * DT * np.cos(heading - path_sample(arr.path_heading, st.s))
    h_p = path_sample(arr.path_heading, s)
    err = xy - path_sample(arr.path, s)
    s = s + err[..., 0] * np.cos(h_p) + err[..., 1] * np.sin(h_p)
    return replace(st, xy=xy, heading=heading, vel=vel, v=v_new, s=s)


def step(arr: SimArrays, st: SimState, t: int, warmup: int) -> SimState:
    """Advance every agent from simulated step t to t + 1."""
    rec = t - warmup
    lookahead = 2.5 + 0.5 * st.v
    target = path_sample(arr.path, st.s + lookahead)
    # the connector's curve is only anticipated once the future has begun (turn hidden in history)
    hidden = (rec < FUTURE_START) & (st.s < arr.s_line - 1.0)
    acc = _free_accel(arr, st, hidden)
    inter = _interaction(arr, st, t, hidden)
    hold, line_acc, st = _stop_line(arr, st, t)
    acc = acc - arr.a_max * inter
    acc = np.where(hold, np.minimum(acc, line_acc), acc)
    acc = np.clip(acc, -7.0, arr.a_max)
    return _integrate(arr, st, acc, target)


def run(arr: SimArrays, st: SimState, start: int, stop: int, warmup: int,
        capture: int | None = None) -> tuple[dict[str, np.ndarray], SimState | None]:
    """Steps start .. stop - 1 from state `st` -> recorded xy/heading/vel/s [S, V, stop - start(, 2)], captured state."""
    S, V = st.s.shape
    n = stop - start
    out = {"xy": np.zeros((S, V, n, 2)), "heading": np.zeros((S, V, n)), "vel": np.zeros((S, V, n, 2)),
           "s": np.zeros((S, V, n))}
    captured = None
    for t in range(start, stop):
        if t == capture:
            captured = st.select(slice(None))
        k = t - start
        out["xy"][:, :, k], out["heading"][:, :, k], out["vel"][:, :, k], out["s"][:, :, k] = (
            st.xy, st.heading, st.vel, st.s)
        st = step(arr, st, t, warmup)
    return out, captured


def _results(arr: SimArrays, out: dict[str, np.ndarray], captured: SimState | None) -> list[SimResult]:
    res = []
    for i, n in enumerate(arr.num_agents):
        state = captured.select([i], n) if captured is not None else None
        res.append(SimResult(out["xy"][i, :n], out["heading"][i, :n], out["vel"][i, :n], out["s"][i, :n], state))
    return res


def simulate(scenes: list[SimScene], num_steps: int, warmup: int, capture: int | None = None,
             stop: int | None = None) -> list[SimResult]:
    """Run every scene of the batch for num_steps steps; step `warmup` is the first recorded one.

    `capture`: also return each scene's state at the start of that step; `stop`: end early.
    """
    arr = pack(scenes, num_steps)
    out, captured = run(arr, initial_state(arr), 0, num_steps if stop is None else stop, warmup, capture)
    return _results(arr, out, captured)


def simulate_from(scenes: list[SimScene], state: SimState, start: int, num_steps: int,
                  warmup: int) -> list[SimResult]:
    """Continue the scenes from `state` [S, V] at step `start` to num_steps: results hold steps start .. num_steps - 1."""
    arr = pack(scenes, num_steps)
    if state.s.shape != arr.s0.shape:
        raise ValueError(f"state has shape {state.s.shape}, the scenes pack to {arr.s0.shape}")
    out, _ = run(arr, state.select(slice(None)), start, num_steps, warmup)
    return _results(arr, out, None)
