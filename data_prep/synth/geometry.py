"""Polyline helpers shared by the synthetic generator: resampling, Bezier curves, headings."""

from __future__ import annotations

import numpy as np

POINT_SPACING = 0.5  # metres between consecutive map points, as in WOMD


def resample(polyline: np.ndarray, spacing: float = POINT_SPACING) -> np.ndarray:
    """Resample a [n, 2] polyline at uniform arc length `spacing` (the end point is kept)."""
    d = polyline[1:] - polyline[:-1]
    seg = np.sqrt(d[:, 0] ** 2 + d[:, 1] ** 2)
    s = np.empty(len(polyline))
    s[0] = 0.0
    np.cumsum(seg, out=s[1:])
    total = s[-1]
    num = max(int(total / spacing + 1e-9), 1)
    t = np.arange(num + 1) * spacing
    if total - t[-1] > 0.25 * spacing:
        t = np.append(t, total)
    else:
        t[-1] = total
    if len(polyline) == 2:
        f = (t / total)[:, None]
        return polyline[0] + f * d[0]
    # repeated points would make the arc length non-increasing: np.interp needs it increasing
    keep = np.concatenate([[True], seg > 1e-9])
    s, polyline = s[keep], polyline[keep]
    return np.stack([np.interp(t, s, polyline[:, 0]), np.interp(t, s, polyline[:, 1])], axis=1)


def bezier(p0: np.ndarray, p1: np.ndarray, p2: np.ndarray, p3: np.ndarray | None = None, n: int = 64) -> np.ndarray:
    """Quadratic (p0, p1, p2) or cubic (p0..p3) Bezier curve sampled at n points: [n, 2]."""
    t = np.linspace(0.0, 1.0, n)[:, None]
    if p3 is None:
        return (1 - t) ** 2 * p0 + 2 * (1 - t) * t * p1 + t**2 * p2
    return (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * p1 + 3 * (1 - t) * t**2 * p2 + t**3 * p3


def corner(p0: np.ndarray, d0: np.ndarray, p1: np.ndarray, d1: np.ndarray) -> np.ndarray:
    """Smooth curve from p0 (travelling along d0) to p1 (leaving along d1): [n, 2]."""
    # control point where the two tangent lines meet; nearly parallel lines give a straight join
    a = np.stack([d0, -d1], axis=1)
    if abs(np.linalg.det(a)) < 0.2:
        return bezier(p0, 0.5 * (p0 + p1), p1, n=32)
    t0, _ = np.linalg.solve(a, p1 - p0)
    if t0 <= 0:
        return bezier(p0, 0.5 * (p0 + p1), p1, n=32)
    return bezier(p0, p0 + t0 * d0, p1, n=64)


def headings(polyline: np.ndarray) -> np.ndarray:
    """Direction of travel at each point of a [n, 2] polyline (radians)."""
    d = np.gradient(polyline, axis=0)
    return np.arctan2(d[:, 1], d[:, 0])


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def unit(theta: float) -> np.ndarray:
    """Unit vector at angle theta."""
    return np.array([np.cos(theta), np.sin(theta)])
