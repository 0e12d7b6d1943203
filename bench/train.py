"""Training throughput and peak memory of the demo and paper configs on this CPU.

Run: .venv/bin/python bench/train.py [--num-scenes 64] [--steps 10]. Writes bench/results/train.json
and prints it.

Data: `flows synth` + `flows prep` of a small train split in a temporary directory. Each config
runs in its own child process (so the peak RSS is that config's own) a manual loop over the same
FlowsModule + FlowsDataModule that `flows fit` builds: the step is split into data (waiting on
the loader), forward (the full objective), backward and optimizer (optimiser + LR schedule + EMA
update), each read after a device synchronisation. Two kinds of step alternate, so load changes on
the shared machine hit both alike:
- `full`: as `FlowsModule.training_step` + `optimizer_step` (EMA teacher gives the consistency
  targets; EMA updated after the optimiser step);
- `bare`: no teacher (consistency loss off, no teacher forward) and no EMA update.
The overhead ratio is median compute time (forward + backward + optimizer) of `full` / `bare`.
Throughput is batch size / median full step time (data included) of the `full` steps.
The paper config (configs/experiment/flows_womd.yaml, D = 256, 6 encoder layers) keeps its model
and per-scene sizes (max_agents 128, max_map 768) but its batch is shrunk (default 4) to fit CPU.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from flows.io.atomic import atomic_write_text

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results" / "train.json"
CONFIGS = {
    "demo": (ROOT / "configs" / "demo.yaml", []),
    "paper": (ROOT / "configs" / "experiment" / "flows_womd.yaml", ["data.num_workers=1"]),
}
TARGETS = {"loader_wait_fraction_max": 0.05, "ema_teacher_overhead_ratio_max": 1.35}


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def prepare_data(out: Path, num_scenes: int, seed: int) -> Path:
    """out/data/train prepared from synthetic scenes."""
    from data_prep.synthetic_split import write_synthetic_split

    data = out / "data"
    write_synthetic_split(out / "raw", data / "train", num_scenes, seed, "train")
    return data


def _loop_forever(loader):
    while True:
        yield from loader


def run_config(name: str, data_root: str, steps: int, warmup: int, batch_size: int | None) -> dict:
    """Measure one config in this process (the child's entry point)."""
    from flows.config.compose import load_config
    from flows.evaluation import to_device
    from flows.model.ema import ema_update, warmup_decay
    from flows.train import build_datamodule, build_module

    path, extra = CONFIGS[name]
    overrides = [f"data.root={data_root}", *extra, "optim.total_steps=100000", "optim.warmup_steps=0"]
    if batch_size is not None:
        overrides.append(f"data.batch_size={batch_size}")
    cfg = load_config(path, overrides)
    torch.manual_seed(int(cfg.seed))
    dm = build_datamodule(cfg)
    module = build_module(cfg, dm.normalization)
    module.train()
    device = torch.device("cpu")
    module.to(device)
    opt_cfg = module.configure_optimizers()
    opt, sched = opt_cfg["optimizer"], opt_cfg["lr_scheduler"]["scheduler"]
    loader = dm.train_dataloader()
    batches = _loop_forever(loader)
    tau = float(module.inference_cfg["tau"])
    times: dict[str, dict[str, list[float]]] = {k: {"data": [], "forward": [], "backward": [], "optimizer": []}
                                                 for k in ("full", "bare")}
    scenes_per_step: list[int] = []
    sizes: list[tuple[float, float, float]] = []
    for i in range(2 * (warmup + steps)):
        kind = "full" if i % 2 == 0 else "bare"
        _sync(device)
        t0 = time.perf_counter()
        batch = to_device(next(batches), device)
        t1 = time.perf_counter()
        module.ema_model.eval()  # as training_step: the teacher never uses dropout
        teacher = module.ema_model if kind == "full" else None
        losses = module.objective(module.model, batch, teacher=teacher, tau=tau)
        _sync(device)
        t2 = time.perf_counter()
        losses["total"].backward()
        _sync(device)
        t3 = time.perf_counter()
        opt.step()
        sched.step()
        opt.zero_grad(set_to_none=True)
        if kind == "full":  # as FlowsModule.optimizer_step
            decay = float(module.optim_cfg["ema_decay"])
            if module.optim_cfg["ema_warmup"]:
                decay = warmup_decay(decay, int(module.ema_updates))
            ema_update(module.ema_model, module.model, decay)
            module.ema_updates += 1
        _sync(device)
        t4 = time.perf_counter()
        if i >= 2 * warmup:
            for part, dt in zip(("data", "forward", "backward", "optimizer"), (t1 - t0, t2 - t1, t3 - t2, t4 - t3), strict=True):
                times[kind][part].append(dt * 1e3)
            if kind == "full":
                scenes_per_step.append(int(batch["target_mask"].shape[0]))
                sizes.append((float(batch["agent_mask"].sum(-1).float().mean()), float(batch["map_mask"].sum(-1).float().mean()),
                              float(batch["target_mask"].sum(-1).float().mean())))
    if not torch.isfinite(losses["total"]):
        raise SystemExit(f"bench/train.py: {name}: non-finite loss {losses['total']}")

    def summary(kind: str) -> dict:
        t = times[kind]
        step = [sum(parts) for parts in zip(*t.values(), strict=True)]
        compute = [f + b + o for f, b, o in zip(t["forward"], t["backward"], t["optimizer"], strict=True)]
        med = {f"{k}_ms_median": round(statistics.median(v), 2) for k, v in t.items()}
        return {
            **med,
            "step_ms_median": round(statistics.median(step), 2),
            "step_ms_min": round(min(step), 2),
            "compute_ms_median": round(statistics.median(compute), 2),
            "loader_wait_fraction": round(sum(t["data"]) / sum(step), 4),
            "split_fraction_of_step": {k: round(sum(v) / sum(step), 4) for k, v in t.items()},
        }

    # end the loader's workers so that RUSAGE_CHILDREN holds their peak RSS
    batches.close()
    del batches, loader
    gc.collect()
    full, bare = summary("full"), summary("bare")
    n_params = sum(p.numel() for p in module.model.parameters())
    return {
        "config": str(path.relative_to(ROOT)),
        "overrides": overrides,
        "batch_size": int(cfg.data.batch_size),
        "num_workers": int(cfg.data.num_workers),
        "max_agents": int(cfg.data.max_agents),
        "max_map": int(cfg.data.max_map),
        "d_model": int(cfg.model.encoder.d_model),
        "parameters": n_params,
        "per_scene_in_batches": {k: round(statistics.mean(v), 1) for k, v in
                                 zip(("agents", "map_segments", "targets"), zip(*sizes, strict=True), strict=True)},
        "measured_steps_per_kind": steps,
        "warmup_steps_per_kind": warmup,
        "scenes_per_s": round(statistics.mean(scenes_per_step) / (full["step_ms_median"] / 1e3), 2),
        "full_step": full,
        "bare_step": bare,
        "ema_teacher_overhead_ratio": round(full["compute_ms_median"] / bare["compute_ms_median"], 3),
        "loader_wait_fraction": full["loader_wait_fraction"],
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "peak_rss_largest_loader_worker_mb": round(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024, 1),
        "final_loss": float(losses["total"].detach()),
    }


def main() -> int:
    """Prepare data once, measure each config in a child process, write and print the JSON."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--num-scenes", type=int, default=64)
    p.add_argument("--steps", type=int, default=6, help="measured steps of each kind (full, bare) per config")
    p.add_argument("--warmup", type=int, default=2, help="untimed steps of each kind first")
    p.add_argument("--paper-batch-size", type=int, default=4, help="the paper config's batch, shrunk for CPU (paper: 30/GPU)")
    p.add_argument("--configs", default="demo,paper")
    p.add_argument("--seed", type=int, default=0)
    # one thread: on the shared 2-core machine two threads spin-wait on each other (a trial here: 5x slower steps)
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    # internal: one config in this process
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)
    p.add_argument("--data-root", default=None, help=argparse.SUPPRESS)
    p.add_argument("--child-out", default=None, help=argparse.SUPPRESS)
    p.add_argument("--batch-size", type=int, default=None, help=argparse.SUPPRESS)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    if args.child:
        result = run_config(args.child, args.data_root, args.steps, args.warmup, args.batch_size)
        Path(args.child_out).write_text(json.dumps(result))
        return 0

    start = time.time()
    load_start = list(os.getloadavg())
    results: dict = {}
    with tempfile.TemporaryDirectory(prefix="flows-bench-train-") as tmp:
        t0 = time.perf_counter()
        data = prepare_data(Path(tmp), args.num_scenes, args.seed)
        prep_s = time.perf_counter() - t0
        for name in args.configs.split(","):
            out = Path(tmp) / f"{name}.json"
            cmd = [sys.executable, str(Path(__file__).resolve()), "--child", name, "--data-root", str(data),
                   "--child-out", str(out), "--steps", str(args.steps), "--warmup", str(args.warmup),
                   "--threads", str(args.threads)]
            if name == "paper":
                cmd += ["--batch-size", str(args.paper_batch_size)]
            t0 = time.perf_counter()
            proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
            if proc.returncode != 0:
                raise SystemExit(f"bench/train.py: config {name} failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-4000:]}")
            results[name] = {**json.loads(out.read_text()), "wall_s": round(time.perf_counter() - t0, 1)}
            print(f"{name}: {results[name]['scenes_per_s']} scenes/s, step {results[name]['full_step']['step_ms_median']} ms, "
                  f"EMA+teacher ratio {results[name]['ema_teacher_overhead_ratio']}, loader wait "
                  f"{100 * results[name]['loader_wait_fraction']:.1f} %", flush=True)
    report = {
        "benchmark": "train",
        "machine": {
            "platform": platform.platform(), "cpus": os.cpu_count(), "torch_threads": torch.get_num_threads(),
            "torch": torch.__version__, "device": "cpu",
            "load_average_at_start": load_start, "load_average_at_end": list(os.getloadavg()),
            "note": "2-core machine shared with other jobs: timings are noisy",
        },
        "data": {"source": "flows synth + flows prep (temporary)", "num_scenes": args.num_scenes, "seed": args.seed,
                 "prep_wall_s": round(prep_s, 1)},
        "targets": TARGETS,
        "configs": results,
        "checks": {
            name: {
                "loader_wait_fraction": r["loader_wait_fraction"],
                "loader_wait_ok": r["loader_wait_fraction"] <= TARGETS["loader_wait_fraction_max"],
                "ema_teacher_overhead_ratio": r["ema_teacher_overhead_ratio"],
                "ema_teacher_overhead_ok": r["ema_teacher_overhead_ratio"] <= TARGETS["ema_teacher_overhead_ratio_max"],
            } for name, r in results.items()
        },
        "wall_s": round(time.time() - start, 1),
    }
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(RESULTS, json.dumps(report, indent=1) + "\n")
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
