"""Predictions npz files (contracts section 6): write atomically, read with full validation."""

from __future__ import annotations

import os
from collections import Counter

import numpy as np

from flows.io.atomic import atomic_write

KEYS = ("scenario_id", "object_id", "trajectory", "score")
VALID_STEPS = (80, 16)


class PredictionsError(ValueError):
    """Invalid predictions; the message names the source and lists every problem."""

    def __init__(self, source: str, problems: list[str]) -> None:
        self.source = source
        self.problems = problems
        super().__init__(f"{source}: invalid predictions:\n  - " + "\n  - ".join(problems))


def validate_predictions(pred: dict, source: str = "predictions") -> dict:
    """Check keys, shapes, dtypes, finiteness and unique (scenario_id, object_id); return normalised arrays.

    Returns a dict with `scenario_id` [R] str, `object_id` [R] int64, `trajectory` [R, K, T, 2]
    float32 (T = 80 or 16), `score` [R, K] float32. Raises PredictionsError listing all problems.
    """
    problems = [f"missing key {k!r}" for k in KEYS if k not in pred]
    if problems:
        raise PredictionsError(source, problems)
    scenario_id = np.asarray(pred["scenario_id"]).astype(str)
    object_id = np.asarray(pred["object_id"])
    trajectory = np.asarray(pred["trajectory"])
    score = np.asarray(pred["score"])
    rows = scenario_id.shape[0] if scenario_id.ndim == 1 else None
    if scenario_id.ndim != 1:
        problems.append(f"scenario_id must be [R], got shape {scenario_id.shape}")
    if object_id.ndim != 1 or (rows is not None and object_id.shape[0] != rows):
        problems.append(f"object_id must be [R={rows}], got shape {object_id.shape}")
    elif not np.issubdtype(object_id.dtype, np.integer):
        problems.append(f"object_id must be integers, got dtype {object_id.dtype}")
    if trajectory.ndim != 4 or trajectory.shape[-1] != 2 or trajectory.shape[2] not in VALID_STEPS:
        problems.append(f"trajectory must be [R, K, 80 or 16, 2], got shape {trajectory.shape}")
    elif rows is not None and trajectory.shape[0] != rows:
        problems.append(f"trajectory has {trajectory.shape[0]} rows, scenario_id has {rows}")
    elif trajectory.shape[1] < 1:
        problems.append("trajectory has no modes (K = 0)")
    if trajectory.ndim == 4 and score.shape != trajectory.shape[:2]:
        problems.append(f"score must be [R, K] = {trajectory.shape[:2]}, got shape {score.shape}")
    for name, arr in (("trajectory", trajectory), ("score", score)):
        if not np.issubdtype(arr.dtype, np.number):
            problems.append(f"{name} must be numeric, got dtype {arr.dtype}")
        elif arr.size and not np.isfinite(arr).all():
            bad = np.nonzero(~np.isfinite(arr.reshape(arr.shape[0], -1)).all(axis=1))[0]
            named = ""
            if rows is not None and arr.shape[0] == rows and object_id.shape == (rows,):
                named = " in rows " + ", ".join(f"scenario {scenario_id[r]} object {object_id[r]}" for r in bad[:10])
            problems.append(f"{name} has NaN or infinite values ({len(bad)} rows){named}")
    if not problems:
        dups = [k for k, n in Counter(zip(scenario_id.tolist(), object_id.tolist(), strict=True)).items() if n > 1]
        if dups:
            listed = ", ".join(f"scenario {s} object {o}" for s, o in dups[:20])
            problems.append(f"{len(dups)} duplicated (scenario_id, object_id): {listed}")
    if problems:
        raise PredictionsError(source, problems)
    return {
        "scenario_id": scenario_id,
        "object_id": object_id.astype(np.int64),
        "trajectory": trajectory.astype(np.float32),
        "score": score.astype(np.float32),
    }


def write_predictions(
    path: str | os.PathLike,
    scenario_id,  # [R] str
    object_id,  # [R] int
    trajectory,  # [R, K, T, 2] global frame
    score,  # [R, K]
) -> None:
    """Validate and write a predictions npz atomically (temp file + rename)."""
    pred = validate_predictions(
        {"scenario_id": scenario_id, "object_id": object_id, "trajectory": trajectory, "score": score}, str(path)
    )
    with atomic_write(path) as handle:
        np.savez(handle, **pred)


def read_predictions(path: str | os.PathLike) -> dict:
    """Read and validate a predictions npz (see `validate_predictions` for the returned dict)."""
    try:
        with np.load(path, allow_pickle=False) as data:
            raw = {k: data[k] for k in data.files}
    except (OSError, ValueError) as err:
        raise PredictionsError(str(path), [f"cannot read as npz: {err}"]) from err
    return validate_predictions(raw, str(path))
