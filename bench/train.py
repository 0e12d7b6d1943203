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

`real_size` (issue 16): the same full training step (teacher, optimiser, EMA) on real-size scenes
(bench/real_size.py: the real WOMD sample varied to 55-116 agents and 590-768 map polylines), A/B
against the code of `--baseline-commit` (exported by `git archive` and imported in its own child
processes), children interleaved baseline / this checkout for `--real-rounds` rounds on the same
batches. Per config: scenes/s of both, FLOPs per scene of one step (torch.utils.flop_counter:
forward with the teacher's share, and backward), the fraction of the fp32 matmul rate (1024^2,
measured in each child) achieved, the activation memory of a step per scene (bytes autograd saves
for the backward, distinct storages) and a torch.profiler op table of one step of this checkout.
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


def _draws(seed: int) -> torch.Generator:
    """The objective's own draws (steps, pairs) from a generator of their own: the same for every checkout at a
    step, so the teacher encodes the same scenes on both sides of an A/B (torch's global stream, which dropout
    also draws from, follows each checkout's dropout and would pick other consistency pairs)."""
    return torch.Generator().manual_seed(seed)


def _full_step(module, batch, opt, sched, generator: torch.Generator | None = None) -> None:
    """One training step as FlowsModule.training_step + optimizer_step (teacher, optimiser, LR schedule, EMA)."""
    from flows.model.ema import ema_update, warmup_decay

    module.ema_model.eval()
    losses = module.objective(module.model, batch, teacher=module.ema_model, tau=float(module.inference_cfg["tau"]),
                              generator=generator)
    losses["total"].backward()
    opt.step()
    sched.step()
    opt.zero_grad(set_to_none=True)
    decay = float(module.optim_cfg["ema_decay"])
    if module.optim_cfg["ema_warmup"]:
        decay = warmup_decay(decay, int(module.ema_updates))
    ema_update(module.ema_model, module.model, decay)
    module.ema_updates += 1
    if not torch.isfinite(losses["total"]):
        raise SystemExit(f"bench/train.py: non-finite loss {losses['total']}")


def run_real_size(name: str, steps: int, warmup: int, batch_size: int, seed: int, with_profile: bool) -> dict:
    """Real-size full steps of one config in this process (whichever `flows` is importable: baseline or this checkout)."""
    from real_size import (  # bench/ is the script's directory
        RealSizeScenes,
        SavedActivations,
        best_rates,
        checkout_path,
        keep_freed_memory_if_any,
        matmul_rates,
        minor_faults,
        op_table,
    )
    from torch.utils.flop_counter import FlopCounterMode

    from flows.config.compose import load_config
    from flows.data.collate import collate_scenes
    from flows.train import build_module

    heap = keep_freed_memory_if_any()  # as `flows fit` does at start (the baseline's code may lack it)
    path, extra = CONFIGS[name]
    cfg = load_config(checkout_path(path), [*extra, "optim.total_steps=100000", "optim.warmup_steps=0"])

    scenes = RealSizeScenes(int(cfg.data.max_agents), int(cfg.data.max_map))
    torch.manual_seed(int(cfg.seed))
    module = build_module(cfg, scenes.normalization)
    module.train()
    opt_cfg = module.configure_optimizers()
    opt, sched = opt_cfg["optimizer"], opt_cfg["lr_scheduler"]["scheduler"]
    n_batches = warmup + steps
    samples = scenes.samples(n_batches * batch_size, seed)
    batches = [collate_scenes(samples[i * batch_size:(i + 1) * batch_size]) for i in range(n_batches)]
    mm_before = matmul_rates()
    wall, cpu, faults = [], [], []
    for i, batch in enumerate(batches):
        torch.manual_seed(seed * 1000 + i)  # the same dropout stream for every checkout at step i
        w0, c0, f0 = time.perf_counter(), time.thread_time(), minor_faults()
        _full_step(module, batch, opt, sched, _draws(seed * 1000 + i))
        if i >= warmup:
            wall.append(time.perf_counter() - w0)
            cpu.append(time.thread_time() - c0)
            faults.append(minor_faults() - f0)
    mm_after = matmul_rates()
    mm_by_gemm = {k: round(v, 1) for k, v in best_rates(mm_before, mm_after).items()}
    probe = batches[warmup]
    # FLOPs of one step: forward without and with the teacher (same draws), then backward
    module.ema_model.eval()
    tau = float(module.inference_cfg["tau"])
    torch.manual_seed(seed)
    with FlopCounterMode(display=False) as fc:
        module.objective(module.model, probe, teacher=None, tau=tau, generator=_draws(seed))
    flops_student_fwd = fc.get_total_flops()
    module.model.zero_grad(set_to_none=True)
    torch.manual_seed(seed)
    with SavedActivations(module.model.parameters()) as saved, FlopCounterMode(display=False) as fc:
        losses = module.objective(module.model, probe, teacher=module.ema_model, tau=tau, generator=_draws(seed))
    flops_fwd = fc.get_total_flops()
    with FlopCounterMode(display=False) as fc:
        losses["total"].backward()
    flops_bwd = fc.get_total_flops()
    module.model.zero_grad(set_to_none=True)
    del losses
    B = int(probe["target_mask"].shape[0])
    out = {
        "batch_size": batch_size,
        "per_scene_in_batches": {
            "agents": round(statistics.mean(float(b["agent_mask"].sum(-1).float().mean()) for b in batches), 1),
            "map_segments": round(statistics.mean(float(b["map_mask"].sum(-1).float().mean()) for b in batches), 1),
            "padded_tokens_fraction": round(statistics.mean(
                1 - float(torch.cat([b["agent_mask"], b["map_mask"]], 1).float().mean()) for b in batches), 3),
        },
        "step_s": [round(x, 4) for x in wall],
        "step_cpu_s": [round(x, 4) for x in cpu],
        "minor_page_faults_per_step": faults,
        "allocator": heap,
        # fractions are of the faster CPU GEMM (the rate this machine can reach), both recorded
        "matmul_gflops_fp32_1024": max(mm_by_gemm.values()),
        "matmul_gflops_fp32_1024_by_gemm": mm_by_gemm,
        "flops_per_scene": (flops_fwd + flops_bwd) / B,
        "flops_per_scene_parts": {"forward_student": flops_student_fwd / B, "forward_teacher": (flops_fwd - flops_student_fwd) / B,
                                  "backward": flops_bwd / B},
        "activation_bytes_per_scene": saved.nbytes / B,
        "parameters": sum(p.numel() for p in module.model.parameters()),
    }
    if with_profile:
        from torch.profiler import ProfilerActivity, profile

        with profile(activities=[ProfilerActivity.CPU]) as prof:
            _full_step(module, batches[-1], opt, sched, _draws(seed))
        out["profile_table"] = op_table(prof)
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=25), flush=True)
    return out


def gpu_batch_fit(parameters: int, activation_mb_per_scene: float) -> dict:
    """Scenes per GPU that fit 24 GB and 80 GB from the measured activations per scene (fp32 training)."""
    # static: fp32 weights, gradients, Adam's two moments and the EMA copy (5 copies of the parameters)
    static_mb = 5 * parameters * 4 / 2**20
    reserve_mb = 1024.0  # CUDA context and kernels
    usable = 0.85  # allocator fragmentation and the backward's transient buffers
    fit = {f"{gb}GB": int((gb * 1000**3 / 2**20 * usable - reserve_mb - static_mb) // activation_mb_per_scene)
           for gb in (24, 80)}
    return {**fit, "assumptions": f"fp32; static {static_mb:.0f} MB (weights, grads, Adam, EMA) + {reserve_mb:.0f} MB "
                                  f"context; {usable:.0%} of the card usable; activations scale linearly with the batch"}


def real_size_ab(tmp: Path, names: list[str], args) -> dict:
    """Interleaved A/B of the real-size step: baseline children (its `flows`) and this checkout's."""
    from real_size import best_rates, export_baseline, git_head

    base = export_baseline(args.baseline_commit, tmp / "baseline")
    runs: dict[str, dict[str, list[dict]]] = {}
    for name in names:
        batch = args.paper_batch_size if name == "paper" else args.real_demo_batch_size
        runs[name] = {"baseline": [], "current": []}
        for r in range(args.real_rounds):
            for which in ("baseline", "current"):
                out = tmp / f"real-{name}-{which}-{r}.json"
                cmd = [sys.executable, str(Path(__file__).resolve()), "--child-real", name, "--child-out", str(out),
                       "--steps", str(args.real_steps), "--warmup", str(args.real_warmup), "--batch-size", str(batch),
                       "--threads", str(args.threads), "--seed", str(args.seed)]
                if which == "current" and r == args.real_rounds - 1:
                    cmd.append("--profile")
                env = dict(os.environ)
                if which == "baseline":
                    env["PYTHONPATH"] = base["pythonpath"]
                t0 = time.perf_counter()
                proc = subprocess.run(cmd, cwd=base["root"] if which == "baseline" else ROOT, env=env,
                                      capture_output=True, text=True)
                if proc.returncode != 0:
                    raise SystemExit(f"bench/train.py: real-size {name} ({which}) failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-4000:]}")
                if "--profile" in cmd:
                    print(f"== torch.profiler, real-size {name} step (this checkout), top ops by self CPU time", flush=True)
                    print(proc.stdout, flush=True)
                res = json.loads(out.read_text())
                res["wall_s"] = round(time.perf_counter() - t0, 1)
                runs[name][which].append(res)
                print(f"real-size {name} {which} round {r}: step median {statistics.median(res['step_s']):.2f} s "
                      f"(batch {batch})", flush=True)
    report: dict = {"baseline_commit": base["commit"], "commit": git_head(), "rounds": args.real_rounds,
                    "steps_per_round": args.real_steps, "warmup_per_round": args.real_warmup, "configs": {}}
    for name, both in runs.items():
        cur, bas = both["current"], both["baseline"]
        batch = cur[0]["batch_size"]

        def rate(rs, key="step_s", batch=batch):
            return batch / statistics.median([x for r in rs for x in r[key]])

        flops = cur[0]["flops_per_scene"]
        by_gemm = best_rates(*(r["matmul_gflops_fp32_1024_by_gemm"] for r in cur))
        mm = max(by_gemm.values())
        # on a shared machine noise only adds time: the fastest step of each side is the least
        # disturbed (bench/latency.py takes best-of too); the median-based speedup is the headline
        fastest = {side: min(x for r in rs for x in r["step_s"]) for side, rs in (("current", cur), ("baseline", bas))}
        sps = rate(cur)
        report["configs"][name] = {
            "config": str(CONFIGS[name][0].relative_to(ROOT)),
            "batch_size": batch,
            "per_scene_in_batches": cur[0]["per_scene_in_batches"],
            "scenes_per_s": round(sps, 3),
            "baseline_scenes_per_s": round(rate(bas), 3),
            "baseline_commit": base["commit"],
            "speedup": round(sps / rate(bas), 3),
            "fastest_step_s": fastest,
            "speedup_fastest_step": round(fastest["baseline"] / fastest["current"], 3),
            "scenes_per_cpu_s": round(rate(cur, "step_cpu_s"), 3),
            "baseline_scenes_per_cpu_s": round(rate(bas, "step_cpu_s"), 3),
            "speedup_cpu_time": round(rate(cur, "step_cpu_s") / rate(bas, "step_cpu_s"), 3),
            "flops_per_scene": flops,
            "flops_per_scene_parts": cur[0]["flops_per_scene_parts"],
            "baseline_flops_per_scene": bas[0]["flops_per_scene"],
            "matmul_gflops_fp32_1024": mm,
            "matmul_gflops_fp32_1024_by_gemm": by_gemm,
            "achieved_gflops": round(flops * sps / 1e9, 2),
            "matmul_fraction": round(flops * sps / 1e9 / mm, 4),
            "baseline_matmul_fraction": round(bas[0]["flops_per_scene"] * rate(bas) / 1e9
                                              / max(r["matmul_gflops_fp32_1024"] for r in bas), 4),
            "peak_activation_mb_per_scene": round(cur[0]["activation_bytes_per_scene"] / 2**20, 1),
            "baseline_peak_activation_mb_per_scene": round(bas[0]["activation_bytes_per_scene"] / 2**20, 1),
            "parameters": cur[0]["parameters"],
            "step_s": {"current": [r["step_s"] for r in cur], "baseline": [r["step_s"] for r in bas]},
            "allocator": {"current": cur[0].get("allocator"), "baseline": bas[0].get("allocator")},
            "minor_page_faults_per_step": {"current": [r.get("minor_page_faults_per_step") for r in cur],
                                           "baseline": [r.get("minor_page_faults_per_step") for r in bas]},
            "profile_table": next((r["profile_table"] for r in cur if "profile_table" in r), None),
        }
    return report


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
    p.add_argument("--real-size", default="demo,paper", help="configs of the real-size A/B ('' skips it)")
    p.add_argument("--baseline-commit", default=None, help="code compared against (default: real_size.BASELINE_COMMIT)")
    p.add_argument("--real-rounds", type=int, default=2, help="interleaved baseline/current child pairs per config")
    p.add_argument("--real-steps", type=int, default=3, help="measured real-size steps per child")
    p.add_argument("--real-warmup", type=int, default=1, help="untimed real-size steps per child")
    p.add_argument("--real-demo-batch-size", type=int, default=8, help="the demo config's real-size batch (its own)")
    p.add_argument("--skip-synthetic", action="store_true", help="only the real-size A/B (keeps the synthetic figures of the previous results file)")
    p.add_argument("--out", type=Path, default=RESULTS, help="results file (default bench/results/train.json; another path for side checks)")
    p.add_argument("--child-real", default=None, help=argparse.SUPPRESS)
    p.add_argument("--profile", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    if args.child_real:
        result = run_real_size(args.child_real, args.steps, args.warmup, args.batch_size, args.seed, args.profile)
        Path(args.child_out).write_text(json.dumps(result))
        return 0
    if args.baseline_commit is None:
        from real_size import BASELINE_COMMIT

        args.baseline_commit = BASELINE_COMMIT
    if args.child:
        result = run_config(args.child, args.data_root, args.steps, args.warmup, args.batch_size)
        Path(args.child_out).write_text(json.dumps(result))
        return 0

    start = time.time()
    load_start = list(os.getloadavg())
    results: dict = {}
    prep_s = None
    previous = json.loads(args.out.read_text()) if args.out.is_file() else {}
    real: dict | None = None
    with tempfile.TemporaryDirectory(prefix="flows-bench-train-") as tmp:
        if args.skip_synthetic:
            results = previous.get("configs", {})
        else:
            t0 = time.perf_counter()
            data = prepare_data(Path(tmp), args.num_scenes, args.seed)
            prep_s = time.perf_counter() - t0
        for name in ([] if args.skip_synthetic else args.configs.split(",")):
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
        if args.real_size:
            real = real_size_ab(Path(tmp), args.real_size.split(","), args)
            for name, r in real["configs"].items():
                r["gpu_batch_fit"] = gpu_batch_fit(r["parameters"], r["peak_activation_mb_per_scene"])
                print(f"real-size {name}: {r['scenes_per_s']} scenes/s vs baseline {r['baseline_scenes_per_s']} "
                      f"(x{r['speedup']}; fastest step x{r['speedup_fastest_step']}; CPU time x{r['speedup_cpu_time']}), {r['flops_per_scene'] / 1e9:.1f} GFLOP/scene, "
                      f"{100 * r['matmul_fraction']:.1f} % of the fp32 matmul rate, "
                      f"{r['peak_activation_mb_per_scene']} MB activations/scene", flush=True)
    report = {
        "benchmark": "train",
        "machine": {
            "platform": platform.platform(), "cpus": os.cpu_count(), "torch_threads": torch.get_num_threads(),
            "torch": torch.__version__, "device": "cpu",
            "load_average_at_start": load_start, "load_average_at_end": list(os.getloadavg()),
            "note": "2-core machine shared with other jobs: timings are noisy",
        },
        "data": previous.get("data") if args.skip_synthetic else {
            "source": "flows synth + flows prep (temporary)", "num_scenes": args.num_scenes, "seed": args.seed,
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
    if real is not None:
        report["real_size"] = real
    elif "real_size" in previous:
        report["real_size"] = previous["real_size"]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out, json.dumps(report, indent=1) + "\n")
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
