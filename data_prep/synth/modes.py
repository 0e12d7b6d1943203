"""Six trajectories and their scores from M sampled futures: weighted k-medoids, score = cluster mass.

Futures are compared by their positions at 3, 5 and 8 s (the metrics' horizons), concatenated;
k-medoids (greedy BUILD, then alternating assignment / medoid update until stable) picks k of the
futures themselves. A medoid within `MERGE_RADIUS` of a heavier one at every horizon adds its mass
to it and is kept with score 0: the same outcome predicted twice would only be a false positive
for mAP. Scores of the other medoids are their clusters' masses (summing to 1).
"""

from __future__ import annotations

import numpy as np

NUM_MODES = 6
MODE_STEPS = (29, 49, 79)  # future steps (0-based) at 3, 5, 8 s
MERGE_RADIUS = 0.25  # m
MAX_ITERS = 100


def _features(futures: np.ndarray) -> np.ndarray:
    return futures[:, list(MODE_STEPS)].reshape(futures.shape[0], -1)


def k_medoids(points: np.ndarray, k: int, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted k-medoids of points [M, D]: medoid indices [k'] (k' = min(k, M)) and assignment [M]."""
    m = len(points)
    d = np.sqrt(((points[:, None] - points[None]) ** 2).sum(-1))  # [M, M]
    k = min(k, m)
    medoids = [int(np.argmin(d @ weights))]
    nearest = d[medoids[0]].copy()
    for _ in range(1, k):
        gain = (weights[None] * np.maximum(nearest[None] - d, 0.0)).sum(-1)  # cost reduction of adding each point
        gain[medoids] = -1.0
        best = int(np.argmax(gain))
        medoids.append(best)
        nearest = np.minimum(nearest, d[best])
    medoids_arr = np.array(medoids)
    for _ in range(MAX_ITERS):
        assign = np.argmin(d[:, medoids_arr], axis=1)
        new = medoids_arr.copy()
        for c in range(k):
            members = np.nonzero(assign == c)[0]
            if len(members):
                cost = d[np.ix_(members, members)] @ weights[members]
                new[c] = members[int(np.argmin(cost))]
        if np.array_equal(new, medoids_arr):
            break
        medoids_arr = new
    return medoids_arr, np.argmin(d[:, medoids_arr], axis=1)


def choose_modes(futures: np.ndarray, k: int = NUM_MODES,
                 weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """futures [M, T, 2] (T >= 80) -> trajectories [k, T, 2] and scores [k] (mass, merged duplicates 0), by score."""
    m = futures.shape[0]
    if m < 1:
        raise ValueError("choose_modes needs at least one future")
    w = np.full(m, 1.0 / m) if weights is None else np.asarray(weights, dtype=np.float64) / np.sum(weights)
    feats = _features(futures)
    medoids, assign = k_medoids(feats, k, w)
    mass = np.array([w[assign == c].sum() for c in range(len(medoids))])
    order = np.argsort(-mass, kind="stable")
    kept: list[int] = []
    score = np.zeros(len(medoids))
    ends = futures[medoids][:, list(MODE_STEPS)]  # [k', 3, 2]
    for c in order:
        home = next((q for q in kept if np.linalg.norm(ends[c] - ends[q], axis=-1).max() < MERGE_RADIUS), None)
        if home is None:
            kept.append(int(c))
            score[c] = mass[c]
        else:
            score[home] += mass[c]
    rank = kept + [int(c) for c in order if int(c) not in kept]
    traj = futures[medoids[rank]]
    scores = score[rank]
    if len(rank) < k:  # fewer futures than modes: repeat the best one with score 0
        pad = k - len(rank)
        traj = np.concatenate([traj, np.repeat(traj[:1], pad, axis=0)])
        scores = np.concatenate([scores, np.zeros(pad)])
    return traj, scores


def spread(futures: np.ndarray, chosen: np.ndarray) -> float:
    """Mean distance at 8 s of the futures [M, T, 2] to their nearest chosen trajectory [k, T, 2] (m)."""
    end = MODE_STEPS[-1]
    d = np.linalg.norm(futures[:, None, end] - chosen[None, :, end], axis=-1)  # [M, k]
    return float(d.min(axis=1).mean())
