"""Tiny data roots and tiny-model overrides for the framework tests (fit, resume, finetune, export, DDP)."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
import time
from pathlib import Path

from data_scene_factory import random_scene, write_split

REPO_ROOT = Path(__file__).resolve().parents[1]
DEMO_CONFIG = REPO_ROOT / "configs" / "demo.yaml"

# D = 16, one layer everywhere, no dropout: a step takes milliseconds on one CPU thread.
TINY_MODEL = [
    "model.encoder.d_model=16", "model.encoder.num_layers=1", "model.encoder.num_heads=2", "model.encoder.ffn_dim=32",
    "model.encoder.num_neighbors=4", "model.encoder.memory_size=4", "model.encoder.dropout=0.0",
    "model.prior.hidden_dim=16", "model.prior.decoder_channels=8", "model.prior.dropout=0.0",
    "model.field.hidden_dim=16", "model.field.num_heads=2", "model.field.time_embed_dim=8", "model.field.num_layers=1",
    "model.scoring.hidden_dim=16", "model.scoring.num_heads=2",
    "optim.warmup_steps=0",
]
TINY_RUN = [
    "data.batch_size=2", "data.eval_batch_size=4", "data.num_workers=0", "data.max_agents=16", "data.max_map=24",
    "logger=csv", "callbacks=minimal", "trainer.accelerator=cpu", "trainer.log_every_n_steps=1",
    "callbacks.checkpoint.train_time_interval_min=0",
]


def make_data_root(root: Path, num_train: int = 8, num_val: int = 4, seed: int = 0) -> Path:
    """root/train and root/val with random scenes (contracts §2 records) in real shards."""
    train = [random_scene(num_agents=10, num_targets=2, num_map=12, seed=seed + i, scenario_id=f"tr{i}") for i in range(num_train)]
    val = [random_scene(num_agents=10, num_targets=2, num_map=12, seed=seed + 1000 + i, scenario_id=f"va{i}") for i in range(num_val)]
    write_split(root / "train", train, "train")
    write_split(root / "val", val, "val")
    return root


def tiny_overrides(data_root: Path, run_dir: Path, *extra: str) -> list[str]:
    """Overrides that shrink any experiment config to the tiny model on `data_root`, writing to `run_dir`."""
    return [f"data.root={data_root}", f"run.dir={run_dir}", *TINY_MODEL, *TINY_RUN, *extra]


def fit_tiny(root: Path, *extra: str, num_train: int = 4, num_val: int = 2) -> tuple[Path, Path]:
    """A tiny model fitted on a tiny data root under `root` (in-process `flows fit`) -> (data root, exported checkpoint)."""
    from flows.cli import main

    data = make_data_root(root / "data", num_train=num_train, num_val=num_val)
    run = root / "run"
    assert main(["fit", "--config", str(DEMO_CONFIG), *tiny_overrides(data, run, *extra)]) == 0
    return data, run / "export" / "flows.ckpt"


def flows_cli(*args: str, env: dict | None = None, timeout: float = 300, check: bool = True) -> subprocess.CompletedProcess:
    """Run `python -m flows ...` in a fresh process (signals, DDP); one thread per process."""
    full_env = {**os.environ, "OMP_NUM_THREADS": "1", "WANDB_MODE": "offline", **(env or {})}
    full_env.pop("FLOWS_RUN_TIMESTAMP", None)
    proc = subprocess.run([sys.executable, "-m", "flows", *args], cwd=REPO_ROOT, env=full_env,
                          capture_output=True, text=True, timeout=timeout)
    if check and proc.returncode != 0:
        raise AssertionError(f"flows {' '.join(args)} failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-5000:]}")
    return proc


def logged_series(run_dir: Path, key: str) -> dict[int, float]:
    """{step: value} of a logged metric over every CSV log version of a run (later versions win)."""
    series: dict[int, float] = {}
    for path in sorted((run_dir / "logs").glob("version_*/metrics.csv"), key=lambda p: int(p.parent.name.split("_")[1])):
        with open(path) as f:
            for row in csv.DictReader(f):
                if row.get(key) not in (None, ""):
                    series[int(row["step"])] = float(row[key])
    return series


def signal_after_first_checkpoint(fit_args: list[str], run_dir: Path, sig: int) -> tuple[int, str, Path]:
    """`flows fit FIT_ARGS` in a subprocess, sent `sig` once run_dir/checkpoints/last.ckpt exists -> (exit status, output, last.ckpt)."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    env.pop("FLOWS_RUN_TIMESTAMP", None)
    proc = subprocess.Popen([sys.executable, "-m", "flows", "fit", *fit_args], cwd=REPO_ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    last = run_dir / "checkpoints" / "last.ckpt"
    deadline = time.time() + 120
    while not last.is_file() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    if not last.is_file():
        proc.kill()
        raise AssertionError(f"training never reached its first checkpoint:\n{proc.communicate()[0][-3000:]}")
    proc.send_signal(sig)
    out, _ = proc.communicate(timeout=120)
    return proc.returncode, out, last
