"""Kinematic bicycle model with pure-pursuit steering along a uniformly sampled path.

Paths are arrays [..., L, 2] with points `PATH_SPACING` metres apart; a position on a path is its
arc length `s`. All functions broadcast over the leading dimensions (scenes, agents).
"""

from __future__ import annotations

import numpy as np

PATH_SPACING = 0.5


def path_sample(values: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Linear interpolation of per-point values [..., L] or [..., L, C] at arc lengths s [...]."""
    num = values.shape[len(s.shape)]
    f = np.clip(s / PATH_SPACING, 0.0, num - 1.000001)
    i = np.floor(f).astype(np.int64)
    w = f - i
    if values.ndim == s.ndim + 1:
        v0 = np.take_along_axis(values, i[..., None], axis=-1)[..., 0]
        v1 = np.take_along_axis(values, i[..., None] + 1, axis=-1)[..., 0]
        return v0 + w * (v1 - v0)
    v0 = np.take_along_axis(values, i[..., None, None], axis=-2)[..., 0, :]
    v1 = np.take_along_axis(values, i[..., None, None] + 1, axis=-2)[..., 0, :]
    return v0 + w[..., None] * (v1 - v0)


def pure_pursuit(xy: np.ndarray, heading: np.ndarray, target: np.ndarray, wheelbase: np.ndarray,
                 max_steer: float) -> np.ndarray:
    """Steering angle that puts the vehicle on an arc through the target point."""
    d = target - xy
    lookahead = np.maximum(np.hypot(d[..., 0], d[..., 1]), 1e-3)
    alpha = np.arctan2(d[..., 1], d[..., 0]) - heading
    return np.clip(np.arctan2(2.0 * wheelbase * np.sin(alpha), lookahead), -max_steer, max_steer)


def bicycle_step(xy: np.ndarray, heading: np.ndarray, speed: np.ndarray, steer: np.ndarray,
                 wheelbase: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One Euler step of the centre-referenced kinematic bicycle; returns xy, heading, velocity [.., 2]."""
    # slip angle at the centre of mass, half way between the axles
    beta = np.arctan(0.5 * np.tan(steer))
    course = heading + beta
    vel = np.stack([speed * np.cos(course), speed * np.sin(course)], axis=-1)
    xy = xy + vel * dt
    heading = heading + speed * np.cos(beta) * np.tan(steer) / wheelbase * dt
    return xy, heading, vel


def speed_limit_profile(path_heading: np.ndarray, lateral_accel: np.ndarray, decel: np.ndarray) -> np.ndarray:
    """Highest speed at each path point that can still slow for every curve ahead: [..., L].

    v(s)^2 = min over s' >= s of (v_curve(s')^2 + 2 b (s' - s)), a reverse running minimum.
    """
    num = path_heading.shape[-1]
    dh = np.diff(path_heading, axis=-1, append=path_heading[..., -1:])
    dh = (dh + np.pi) % (2 * np.pi) - np.pi
    pad = [(0, 0)] * (dh.ndim - 1) + [(2, 2)]
    padded = np.pad(dh, pad, mode="edge")
    smooth = sum(padded[..., k:k + num] for k in range(5)) / 5.0
    kappa = np.abs(smooth) / PATH_SPACING
    s = np.arange(num) * PATH_SPACING
    v2_curve = lateral_accel[..., None] / np.maximum(kappa, 1e-4)
    key = v2_curve + 2.0 * decel[..., None] * s
    run = np.minimum.accumulate(key[..., ::-1], axis=-1)[..., ::-1]
    return np.sqrt(np.maximum(run - 2.0 * decel[..., None] * s, 0.0))
