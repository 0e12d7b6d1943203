"""Lock-step simulation of the vehicles and cyclists of a batch of scenes (numpy, [S, V] arrays).

Each step: desired speed from the path's curve-speed profile, IDM car following towards the
nearest obstacle ahead (vehicles, cyclists, pedestrians) and towards the stop line when a red
light, a stop-at-yellow choice or an unserved stop sign holds the agent; then pure-pursuit
steering and a kinematic bicycle step along the agent's route.
"""

from __future__ import annotations

from dataclasses import dataclass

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
class SimResult:
    """Simulated states of one scene's agents at every simulated step."""

    xy: np.ndarray  # [V, T_sim, 2]
    heading: np.ndarray  # [V, T_sim]
    velocity: np.ndarray  # [V, T_sim, 2]
    s: np.ndarray  # [V, T_sim] arc length along the route


def _stack(scenes: list[SimScene], fn, pad, dtype=np.float64) -> np.ndarray:
    vmax = max(len(sc.agents) for sc in scenes)
    out = np.full((len(scenes), vmax), pad, dtype=dtype)
    for i, sc in enumerate(scenes):
        for j, ag in enumerate(sc.agents):
            out[i, j] = fn(ag)
    return out


def simulate(scenes: list[SimScene], num_steps: int, warmup: int) -> list[SimResult]:
    """Run every scene of the batch for num_steps steps; step `warmup` is the first recorded one."""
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
    b_comf = g("b_comf", 2.0)
    length, width = g("length", 4.0), g("width", 2.0)
    wheelbase = np.where(is_bike, 0.65, 0.6) * length
    v_des, a_max = g("v_des", 1.0), g("a_max", 1.0)
    headway, min_gap = g("headway", 1.0), g("min_gap", 2.0)
    control, road = g("control", 0).astype(np.int64), g("road", 0).astype(np.int64)
    yellow_u, stop_wait, priority = g("yellow_u", 0.5), g("stop_wait", 1.0), g("priority", 0.0)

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

    obs_len = np.concatenate([length, ped_size[..., 0]], axis=1)  # [S, N]
    obs_w = np.concatenate([width, ped_size[..., 1]], axis=1)
    s = g("s0", 0.0)
    v = g("v_init", 0.0)
    xy = path_sample(path, s)
    heading = path_sample(path_heading, s)
    # stop-or-go choice at yellow: -1 undecided, 0 stop, 1 go
    decision = np.full((S, V), -1)
    stopped_for = np.zeros((S, V))
    released = s + 0.5 * length > s_line
    eye = np.eye(V, dtype=bool)[None]

    out_xy = np.zeros((S, V, num_steps, 2))
    out_h = np.zeros((S, V, num_steps))
    out_vel = np.zeros((S, V, num_steps, 2))
    out_s = np.zeros((S, V, num_steps))
    vel = np.stack([v * np.cos(heading), v * np.sin(heading)], axis=-1)
    for t in range(num_steps):
        out_xy[:, :, t], out_h[:, :, t], out_vel[:, :, t], out_s[:, :, t] = xy, heading, vel, s
        rec = t - warmup
        lookahead = 2.5 + 0.5 * v
        target = path_sample(path, s + lookahead)
        # the connector's curve is only anticipated once the future has begun (turn hidden in history)
        hidden = (rec < FUTURE_START) & (s < s_line - 1.0)
        # (the approach lane itself is straight, so before the line no curve limits the speed)
        vlim = np.where(hidden, np.inf, path_sample(vlim_full, s))
        acc = free_road_accel(v, np.minimum(v_des, vlim), a_max)

        # obstacles on the agent's own path ahead (vehicles, cyclists, pedestrians)
        obs_xy = np.concatenate([xy, ped_xy[:, t]], axis=1)  # [S, N, 2], N = V + P
        obs_vel = np.concatenate([vel, ped_vel[:, t]], axis=1)
        obs_ok = np.concatenate([active, ped_ok[:, t]], axis=1)
        rel = obs_xy[:, None] - xy[:, :, None]  # [S, V, N, 2]
        reach = PROBE[-1] + 0.5 * length + 4.0
        cand = obs_ok[:, None] & (rel[..., 0] ** 2 + rel[..., 1] ** 2 < (reach**2)[..., None])
        cand[:, :, :V] &= ~eye
        si, vi, ni = np.nonzero(cand)  # only pairs within reach are probed
        ahead = s[si, vi, None] + 0.5 * length[si, vi, None] + PROBE  # [n, K]
        idx = np.clip(np.rint(ahead / PATH_SPACING).astype(np.int64), 0, num_pts - 1)
        probe = path[si[:, None], vi[:, None], idx]  # [n, K, 2]
        d = probe - obs_xy[si, ni][:, None]
        radius = 0.5 * (width[si, vi] + obs_w[si, ni]) + 0.3
        hit = d[..., 0] ** 2 + d[..., 1] ** 2 < (radius**2)[:, None]
        # while the turn is hidden, conflicts beyond the stop line (on the chosen connector) are not seen
        hit &= ~hidden[si, vi, None] | (ahead <= s_line[si, vi, None])
        first = hit.argmax(axis=1)
        conflict = np.zeros((S, V, V + P), dtype=bool)
        conflict[si, vi, ni] = hit.any(axis=1)
        mutual = conflict[:, :, :V] & conflict[:, :, :V].transpose(0, 2, 1)
        conflict[:, :, :V] &= ~(mutual & (priority[..., None] > priority[:, None, :]))
        keep = conflict[si, vi, ni]
        si, vi, ni, first = si[keep], vi[keep], ni[keep], first[keep]
        h_first = path_heading[si, vi, idx[keep, first]]
        ov = obs_vel[si, ni]
        v_lead = ov[:, 0] * np.cos(h_first) + ov[:, 1] * np.sin(h_first)
        gap = PROBE[first] - 0.5 * obs_len[si, ni] + 1.0
        vp = v[si, vi]
        pair = idm_interaction(vp, vp - v_lead, gap, a_max[si, vi], b_comf[si, vi], headway[si, vi],
                               min_gap[si, vi])
        inter_all = np.zeros((S, V, V + P))
        inter_all[si, vi, ni] = pair
        inter = inter_all.max(axis=-1)

        # stop line: red light, stop-at-yellow, or stop sign not yet served
        gap_line = s_line - s - 0.5 * length
        before = gap_line > -0.2
        state = np.take_along_axis(signal[:, t], road, axis=1)
        sig = (control == CONTROL_SIGNAL) & active
        decide = sig & before & (state == CAUTION) & (decision < 0)
        go = yellow_u < yellow_go_probability(v, gap_line)
        decision = np.where(decide, go.astype(np.int64), decision)
        decision = np.where(sig & (state == GO), -1, decision)
        hold = sig & before & (((state == STOP) & (decision != 1)) | ((state == CAUTION) & (decision == 0)))
        stop_sign = (control == CONTROL_STOP) & active & ~released
        stopped_for = np.where(stop_sign & (v < 0.3) & (gap_line < 4.0), stopped_for + DT, stopped_for)
        released |= (stopped_for >= stop_wait) | (gap_line < -0.2)
        hold |= stop_sign & ~released
        # brake for the line like a driver who aims at it: constant deceleration once it needs 0.8 b_comf
        room = np.maximum(gap_line - 0.5 * min_gap, 0.05)
        need = v * v / (2.0 * room)
        line_acc = np.where(room <= 0.05, -7.0, np.where(need > 0.8 * b_comf, -1.1 * need, np.inf))
        acc = acc - a_max * inter
        acc = np.where(hold, np.minimum(acc, line_acc), acc)
        acc = np.clip(acc, -7.0, a_max)
        v_new = np.maximum(v + acc * DT, 0.0)
        v_avg = 0.5 * (v + v_new)
        steer = pure_pursuit(xy, heading, target, wheelbase, 0.6)
        xy, heading, vel = bicycle_step(xy, heading, v_avg, steer, wheelbase, DT)
        vel = vel * (v_new / np.maximum(v_avg, 1e-9))[..., None]
        v = v_new
        # progress along the path: advance, then project onto the local tangent
        s = s + v_avg * DT * np.cos(heading - path_sample(path_heading, s))
        h_p = path_sample(path_heading, s)
        err = xy - path_sample(path, s)
        s = s + err[..., 0] * np.cos(h_p) + err[..., 1] * np.sin(h_p)
    return [
        SimResult(out_xy[i, : len(sc.agents)], out_h[i, : len(sc.agents)], out_vel[i, : len(sc.agents)],
                  out_s[i, : len(sc.agents)])
        for i, sc in enumerate(scenes)
    ]
