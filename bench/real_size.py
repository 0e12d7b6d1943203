"""Real-size scenes for the benchmarks: the real WOMD sample, its size varied over the range real scenes have.

The shared sample (`../shared/womd_sample`, one validation scenario) is prepared once by `run_prep`
into a temporary split; its sample (55 agents with a valid past, 673 map segments of 20 points at
the paper's limits) is then varied, scene by scene, to A agents and M map segments drawn
uniformly from the range of the real scenarios (55-116 agents, 590-768 map polylines, issue 16):
map segments are dropped at random, or a rigidly moved copy (rotated, shifted 150-250 m) of part
of the scene's agents and segments is added. Tokens carry scene-frame poses and local-frame
features only (docs/contracts.md section 9), so a moved copy is a new, equally real neighbourhood:
only its poses change. Targets and their futures are the real ones. Padding inside a batch is then
what real batches have, since sizes differ scene by scene.
"""

from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = (Path(os.environ.get("FLOWS_SHARED_DIR", ROOT.parent / "shared")) / "womd_sample"
          / "motion_data_one_scenario.tfrecord")
AGENT_RANGE = (55, 116)  # agents with a valid past in the real scenarios (issue 16)
MAP_RANGE = (590, 768)  # map polylines of the real scenarios
_AGENT_KEYS = ("agent_pose", "agent_features", "agent_valid", "agent_type")
_MAP_KEYS = ("map_pose", "map_features", "map_point_valid", "map_type")
_GT_AGENT_KEYS = ("box_future", "box_future_valid", "box_current_valid")


def prepare_real_split(out: Path, split: str = "train", copies: int = 1) -> Path:
    """out/<split>: the real sample prepared by `run_prep` (`copies` records with distinct scenario ids)."""
    from data_prep.prep import run_prep
    from data_prep.proto import scenario_pb2
    from data_prep.tfrecord import iter_records, write_records

    if not SAMPLE.is_file():
        raise FileNotFoundError(f"real WOMD sample {SAMPLE} not found (set FLOWS_SHARED_DIR to the shared folder)")
    base = scenario_pb2.Scenario.FromString(next(iter_records(SAMPLE)).data)
    payloads = []
    root_id = base.scenario_id
    for k in range(copies):
        base.scenario_id = f"{root_id}#{k}"
        payloads.append(base.SerializeToString())
    out.mkdir(parents=True, exist_ok=True)
    raw = out / f"{split}.tfrecord"
    write_records(raw, payloads)
    run_prep(str(raw), out / split, split, progress=False)
    return out / split


def _moved(pose: np.ndarray, angle: float, shift: np.ndarray) -> np.ndarray:
    """Poses [n, 3] rotated by `angle` about the origin and shifted by `shift` [2]."""
    c, s = math.cos(angle), math.sin(angle)
    out = pose.copy()
    out[:, 0] = c * pose[:, 0] - s * pose[:, 1] + shift[0]
    out[:, 1] = s * pose[:, 0] + c * pose[:, 1] + shift[1]
    out[:, 2] = (pose[:, 2] + angle + math.pi) % (2 * math.pi) - math.pi
    return out.astype(pose.dtype)


def resize_sample(sample: dict, num_agents: int, num_map: int, rng: np.random.Generator) -> dict:
    """The sample with `num_agents` agents and `num_map` map segments (targets, their rows first, unchanged)."""
    out = dict(sample)
    out["gt"] = dict(sample["gt"])
    angle = float(rng.uniform(-math.pi, math.pi))
    dist, bearing = float(rng.uniform(150.0, 250.0)), float(rng.uniform(-math.pi, math.pi))
    shift = np.array([dist * math.cos(bearing), dist * math.sin(bearing)])
    a = len(sample["agent_pose"])
    if num_agents > a:  # agents of a moved copy (never targets: target_index keeps pointing at the originals)
        extra = rng.choice(a, size=num_agents - a, replace=num_agents - a > a)
        for key in _AGENT_KEYS:
            add = sample[key][extra]
            out[key] = np.concatenate([sample[key], _moved(add, angle, shift) if key == "agent_pose" else add])
        for key in _GT_AGENT_KEYS:
            out["gt"][key] = np.concatenate([sample["gt"][key], sample["gt"][key][extra]])
    m = len(sample["map_pose"])
    if num_map < m:
        keep = np.sort(rng.choice(m, size=num_map, replace=False))
        for key in _MAP_KEYS:
            out[key] = sample[key][keep]
    elif num_map > m:
        extra = rng.choice(m, size=num_map - m, replace=num_map - m > m)
        for key in _MAP_KEYS:
            add = sample[key][extra]
            out[key] = np.concatenate([sample[key], _moved(add, angle, shift) if key == "map_pose" else add])
    return out


def real_size_samples(sample: dict, count: int, seed: int, max_agents: int, max_map: int) -> list[dict]:
    """`count` variants of the real sample with sizes uniform over the real range, capped at the config's limits.

    A config whose limits are below the real sample's size (the demo: 32 agents, 96 segments) gets
    the real sample at its limits (as its loader would select them): every variant is then equal.
    """
    rng = np.random.default_rng(seed)
    a = len(sample["agent_pose"])
    out = []
    for k in range(count):
        na = min(max_agents, max(a, int(rng.integers(AGENT_RANGE[0], AGENT_RANGE[1] + 1))))
        nm = min(max_map, int(rng.integers(MAP_RANGE[0], MAP_RANGE[1] + 1)))
        v = resize_sample(sample, na, nm, rng)
        v["scenario_id"] = f"{sample['scenario_id']}~{k}"
        out.append(v)
    return out


class RealSizeScenes:
    """The real split (prepared in a temporary directory) and the loader limits -> real-size samples."""

    def __init__(self, max_agents: int, max_map: int, tmp: str | os.PathLike | None = None) -> None:
        from flows.data.dataset import SceneDataset

        self._tmp = tempfile.TemporaryDirectory(prefix="flows-real-size-") if tmp is None else None
        root = Path(tmp if tmp is not None else self._tmp.name)
        split = prepare_real_split(root / "data", "train")
        self.data_root = root / "data"
        dataset = SceneDataset(split, max_agents, max_map)
        self.normalization = dataset.manifest.get("normalization")
        self.sample = dataset[0]
        self.max_agents, self.max_map = max_agents, max_map

    def samples(self, count: int, seed: int = 0) -> list[dict]:
        """`count` real-size variants (see `real_size_samples`)."""
        return real_size_samples(self.sample, count, seed, self.max_agents, self.max_map)
