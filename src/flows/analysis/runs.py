"""Reading finished (or running) run directories: config.yaml, the logged scalars, a sweep's run list.

Steps here are optimizer steps done: Lightning's loggers write the row after n steps as step n - 1,
so a logged step s is read as s + 1 (the validation after 4 steps is at step 4).

Scalars come from the CSV logs (`logs/version_*/metrics.csv`, later launches win at a step), or,
when a run logged no CSV, from its TensorBoard event files (`tensorboard/version_*`).
"""

from __future__ import annotations

import csv
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

SWEEP_FILE = "sweep.json"
WALL_KEY = "time/elapsed_s"
LOSS_KEY = "loss/total"
BEST_METRICS = ("val/mAP", "val/soft_mAP", "val/minADE", "val/minFDE", "val/MissRate", "val/OverlapRate")
# keys that differ between any two runs and say nothing about what was trained
IGNORED_DIFF_PREFIXES = ("run.dir", "provenance")


class RunsError(OSError):
    """A directory given as a run or a sweep that is neither (names the path and what was expected)."""


@dataclass
class Run:
    """One run directory's config and logged scalars {key: {step: value}}."""

    dir: Path
    config: dict[str, Any]
    series: dict[str, dict[int, float]]

    @property
    def monitor(self) -> tuple[str, str]:
        """(callbacks.checkpoint.monitor, mode) of the run (val/mAP, max by default)."""
        ckpt = ((self.config.get("callbacks") or {}).get("checkpoint") or {})
        return str(ckpt.get("monitor") or "val/mAP"), str(ckpt.get("mode") or "max")

    def last(self, key: str) -> float | None:
        """The value of `key` at its last logged step (None when never logged)."""
        s = self.series.get(key) or {}
        return s[max(s)] if s else None

    @property
    def steps(self) -> int | None:
        """The last step any scalar was logged at (the final step: the wall clock logs there at the end of fit)."""
        steps = [max(s) for s in self.series.values() if s]
        return max(steps) if steps else None

    def best(self) -> dict[str, Any] | None:
        """{step, monitor, value, metrics: {val/mAP ...at that step}} at the best monitored value; None if never logged."""
        key, mode = self.monitor
        s = {k: v for k, v in (self.series.get(key) or {}).items() if math.isfinite(v)}
        if not s:
            return None
        step = (max if mode == "max" else min)(s, key=lambda k: (s[k], -k))
        metrics = {m: self.series[m][step] for m in BEST_METRICS if step in (self.series.get(m) or {})}
        return {"step": int(step), "monitor": key, "mode": mode, "value": float(s[step]), "metrics": metrics}


def _csv_series(run_dir: Path) -> dict[str, dict[int, float]]:
    series: dict[str, dict[int, float]] = {}
    versions = sorted((run_dir / "logs").glob("version_*/metrics.csv"), key=lambda p: _version(p.parent.name))
    for path in versions:
        with open(path, newline="") as f:
            for row in csv.DictReader(f):
                step = row.get("step")
                if step in (None, ""):
                    continue
                for key, value in row.items():
                    if key in ("step", "epoch") or value in (None, ""):
                        continue
                    try:
                        series.setdefault(key, {})[int(float(step)) + 1] = float(value)
                    except ValueError as e:
                        raise RunsError(f"{path}: column {key!r} holds {value!r}, expected a number") from e
    return series


def _version(name: str) -> int:
    tail = name.rsplit("_", 1)[-1]
    return int(tail) if tail.isdigit() else -1


def _tensorboard_series(run_dir: Path) -> dict[str, dict[int, float]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    series: dict[str, dict[int, float]] = {}
    for version in sorted((run_dir / "tensorboard").glob("version_*"), key=lambda p: _version(p.name)):
        acc = EventAccumulator(str(version), size_guidance={"scalars": 0})
        acc.Reload()
        for tag in acc.Tags().get("scalars", []):
            for event in acc.Scalars(tag):
                series.setdefault(tag, {})[int(event.step) + 1] = float(event.value)
    return series


def read_run(run_dir: str | os.PathLike) -> Run:
    """A run directory's config.yaml and scalars (CSV logs, else TensorBoard events)."""
    run_dir = Path(run_dir)
    config_path = run_dir / "config.yaml"
    if not config_path.is_file():
        raise RunsError(f"{run_dir}: not a run directory (no config.yaml) and not a sweep (no {SWEEP_FILE})")
    try:
        config = yaml.safe_load(config_path.read_text()) or {}
    except yaml.YAMLError as e:
        raise RunsError(f"{config_path}: not valid YAML: {e}") from e
    if not isinstance(config, dict):
        raise RunsError(f"{config_path}: expected a mapping at the top level")
    series = _csv_series(run_dir)
    if not series and (run_dir / "tensorboard").is_dir():
        series = _tensorboard_series(run_dir)
    return Run(run_dir, config, series)


def read_sweep(sweep_dir: str | os.PathLike) -> dict[str, Any]:
    """A sweep directory's sweep.json (runs[i].name is run i's directory relative to the sweep directory)."""
    path = Path(sweep_dir) / SWEEP_FILE
    try:
        sweep = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise RunsError(f"{path}: not valid JSON: {e}") from e
    if not isinstance(sweep, dict) or not isinstance(sweep.get("runs"), list):
        raise RunsError(f"{path}: expected an object with a 'runs' list")
    return sweep


def expand_run_dirs(paths: list[str | os.PathLike]) -> list[tuple[Path, str | None]]:
    """(run directory, sweep label or None) for each path; a sweep directory stands for its runs, in order."""
    out: list[tuple[Path, str | None]] = []
    for p in map(Path, paths):
        if (p / SWEEP_FILE).is_file():
            for i, entry in enumerate(read_sweep(p)["runs"]):
                if not isinstance(entry, dict) or "name" not in entry:
                    raise RunsError(f"{p / SWEEP_FILE}: runs[{i}] has no 'name' (its directory under {p})")
                values = entry.get("values") or {}
                label = ", ".join(f"{k}={v}" for k, v in values.items()) or str(entry["name"])
                out.append((p / str(entry["name"]), f"{p.name}/{entry['name']}: {label}"))
        else:
            out.append((p, None))
    return out


def flatten(tree: Any, prefix: str = "") -> dict[str, Any]:
    """{'a.b.c': leaf} of a nested mapping (lists are leaves)."""
    if not isinstance(tree, dict):
        return {prefix: tree}
    out: dict[str, Any] = {}
    for k, v in tree.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        out.update(flatten(v, key) if isinstance(v, dict) and v else {key: v})
    return out


def config_diff(first: dict[str, Any], other: dict[str, Any]) -> dict[str, tuple[Any, Any]]:
    """{key: (first's value, other's value)} where the flattened configs differ (run.dir and provenance left out)."""
    a, b = flatten(first), flatten(other)
    keys = sorted(set(a) | set(b))
    missing = "<absent>"
    return {k: (a.get(k, missing), b.get(k, missing)) for k in keys
            if a.get(k, missing) != b.get(k, missing) and not k.startswith(IGNORED_DIFF_PREFIXES)}
