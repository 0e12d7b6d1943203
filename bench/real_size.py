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


# --- shared by the real-size benchmarks (bench/train.py, bench/latency.py) ---

BASELINE_COMMIT = "a95bae9"  # the code before issue 16's speed work


def checkout_path(path: Path) -> Path:
    """`path` (inside this checkout) in the checkout whose `flows` is imported: a baseline child reads its own configs."""
    import flows

    return Path(flows.__file__).resolve().parents[2] / Path(path).resolve().relative_to(ROOT)


def git_head() -> dict:
    """HEAD commit of this checkout and whether tracked files (results files aside) are unchanged from it."""
    from flows.config.provenance import bench_code_state

    return bench_code_state()


def export_baseline(commit: str, dest: Path) -> dict:
    """`git archive` of `commit` into dest (no worktree metadata touched) -> {commit (full), pythonpath}."""
    import subprocess

    full = subprocess.run(["git", "rev-parse", commit], cwd=ROOT, capture_output=True, text=True, check=True).stdout.strip()
    dest.mkdir(parents=True, exist_ok=True)
    archive = subprocess.run(["git", "archive", full], cwd=ROOT, capture_output=True, check=True).stdout
    subprocess.run(["tar", "-x", "-C", str(dest)], input=archive, check=True)
    return {"commit": full, "root": str(dest), "pythonpath": f"{dest / 'src'}{os.pathsep}{dest}"}


def keep_freed_memory_if_any() -> dict:
    """flows.allocator.keep_freed_memory() where the imported flows has it (the `flows` command calls it at start)."""
    import flows

    # looked up in the imported package only: an editable install's finder would otherwise serve a
    # submodule the baseline lacks from the working tree
    if not (Path(flows.__file__).parent / "allocator.py").is_file():
        return {"applied": False, "reason": "this checkout has no flows.allocator"}
    from flows.allocator import keep_freed_memory

    return keep_freed_memory()


def minor_faults() -> int:
    """Minor page faults of this process so far (a fresh page touched for the first time)."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt


def matmul_rates(n: int = 1024, repeats: int = 5) -> dict[str, float]:
    """Achieved GFLOP/s of a plain fp32 n x n product on this machine (best of `repeats`), per CPU GEMM:
    "blas" (`a @ b`, the BLAS torch was built with) and, where this torch has it, "onednn" (the
    product `flows.model.linear` uses; on some CPUs it runs at twice the BLAS rate)."""
    import time

    import torch

    a, b = torch.randn(n, n), torch.randn(n, n)
    products = {"blas": lambda: a @ b}
    # not flows.model.linear.onednn_available: the baseline checkout's children import this file too
    if torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_linear_pointwise"):
        bt = b.t().contiguous()  # [out, in]: x @ b as a linear layer's weight
        products["onednn"] = lambda: torch.ops.mkldnn._linear_pointwise(a, bt, None, "none", [], "")
    rates = {}
    for name, fn in products.items():
        for _ in range(2):
            fn()
        best = math.inf
        for _ in range(repeats):
            t = time.perf_counter()
            fn()
            best = min(best, time.perf_counter() - t)
        rates[name] = 2 * n**3 / best / 1e9
    return rates


def best_rates(*measured: dict[str, float]) -> dict[str, float]:
    """Per CPU GEMM, the highest of several `matmul_rates` results."""
    return {name: max(m[name] for m in measured) for name in measured[0]}


def matmul_gflops(n: int = 1024, repeats: int = 5) -> float:
    """The fp32 matmul rate fractions are taken of: the faster of the CPU GEMMs of `matmul_rates`."""
    return max(matmul_rates(n, repeats).values())


def op_table(prof, rows: int = 15) -> list[dict]:
    """The top `rows` ops of a torch.profiler run by self CPU time: name, calls, self ms, share."""
    events = sorted(prof.key_averages(), key=lambda e: -e.self_cpu_time_total)
    total = sum(e.self_cpu_time_total for e in events) or 1.0
    return [{"op": e.key, "calls": int(e.count), "self_cpu_ms": round(e.self_cpu_time_total / 1e3, 2),
             "share": round(e.self_cpu_time_total / total, 4)} for e in events[:rows]]


class SavedActivations:
    """Bytes of the distinct tensor storages autograd saves for the backward (the activation memory of a step).

    A `torch.autograd.graph.saved_tensors_hooks` context: every tensor packed for the backward is
    counted once by its storage (views of one buffer share it); parameters are excluded (they are
    the model's static memory, not activations).
    """

    def __init__(self, params) -> None:
        import torch

        self._params = {p.untyped_storage().data_ptr() for p in params}
        self._seen: dict[int, int] = {}
        self._hooks = torch.autograd.graph.saved_tensors_hooks(self._pack, lambda x: x)

    def _pack(self, t):
        ptr = t.untyped_storage().data_ptr()
        if ptr not in self._params and ptr not in self._seen:
            self._seen[ptr] = t.untyped_storage().nbytes()
        return t

    def __enter__(self):
        self._hooks.__enter__()
        return self

    def __exit__(self, *exc):
        self._hooks.__exit__(*exc)

    @property
    def nbytes(self) -> int:
        """Distinct saved bytes so far."""
        return sum(self._seen.values())
