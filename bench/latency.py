"""Latency of FlowS inference on this machine: per-part split, step sweep, FLOPs and achieved GFLOP/s.

Run: .venv/bin/python bench/latency.py [--repeats N]. Writes bench/results/latency.json and prints it.
Inputs are synthetic scenes of realistic size (A agents, M map segments of P points, N targets);
latency does not depend on the values, only on the sizes.

`real_size` (issue 16): end-to-end one-step prediction (`FlowsModel.predict`) on real-size scenes
(bench/real_size.py: the real WOMD sample varied to 55-116 agents and 590-768 map polylines, so a
batch pads to its largest scene), at batch 1 (each scene alone) and batch 16, A/B against the code
of `--baseline-commit` in interleaved child processes; FLOPs per scene (torch.utils.flop_counter),
the fraction of the fp32 matmul rate measured in the same child, a torch.profiler op table, and the
FLOP-counted ops of the batch-16 pass replayed alone (bench/counted_ops.py: the time its FLOPs need
at its own shapes, against the rest of the pass), and `inference.compile` against eager in the same
child (`compiled_b16`). `--skip-synthetic --real-size demo` reruns one config: the others stay when
they measured the same clean commit.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import time
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

from flows.config.compose import load_config, to_dict
from flows.data.features import AGENT_FEATURE_DIM, MAP_FEATURE_DIM
from flows.io.atomic import atomic_write_text
from flows.model.flows_model import FlowsModel

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = {"paper": ROOT / "configs" / "experiment" / "flows_womd.yaml", "demo": ROOT / "configs" / "demo.yaml"}
STEPS = (1, 2, 4, 8, 16)


def synthetic_batch(B: int, A: int, M: int, P: int, N: int, T: int = 80, seed: int = 0) -> dict:
    """A collated batch (contracts §4) of B full scenes: every agent, segment and target valid."""
    g = torch.Generator().manual_seed(seed)

    def pose(n: int, spread: float) -> torch.Tensor:
        xy = torch.randn(B, n, 2, generator=g) * spread
        return torch.cat([xy, (torch.rand(B, n, 1, generator=g) * 2 - 1) * math.pi], -1)

    return {
        "agent_pose": pose(A, 30.0),
        "agent_features": torch.randn(B, A, 11, AGENT_FEATURE_DIM, generator=g),
        "agent_valid": torch.ones(B, A, 11, dtype=torch.bool),
        "agent_mask": torch.ones(B, A, dtype=torch.bool),
        "agent_type": torch.randint(1, 4, (B, A), generator=g),
        "map_pose": pose(M, 60.0),
        "map_features": torch.randn(B, M, P, MAP_FEATURE_DIM, generator=g),
        "map_point_valid": torch.ones(B, M, P, dtype=torch.bool),
        "map_mask": torch.ones(B, M, dtype=torch.bool),
        "map_type": torch.randint(0, 21, (B, M), generator=g),
        "target_index": torch.stack([torch.randperm(A, generator=g)[:N] for _ in range(B)]),
        "target_mask": torch.ones(B, N, dtype=torch.bool),
        "target_type": torch.randint(1, 4, (B, N), generator=g),
        "target_future": torch.zeros(B, N, T, 2),
        "target_future_valid": torch.ones(B, N, T, dtype=torch.bool),
        "origin": torch.zeros(B, 3, dtype=torch.float64),
        "target_ids": torch.arange(B * N).reshape(B, N),
        "scenario_id": [f"s{i}" for i in range(B)],
    }


def timed(fn, repeats: int, warmup: int = 1) -> float:
    """Minimum wall time of fn() in ms over repeats (warm-up excluded; the minimum is the least load-disturbed)."""
    return min(timed_interleaved({"f": fn}, repeats, warmup)["f"])


def timed_interleaved(fns: dict, repeats: int, warmup: int = 1) -> dict[str, list[float]]:
    """Wall times (ms) of each fn, interleaved round by round so that load changes hit all of them alike."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[k].append((time.perf_counter() - t0) * 1e3)
    return times


def matmul_gflops(n: int = 1024, repeats: int = 5) -> float:
    """Achieved GFLOP/s of a plain fp32 n x n matmul on this machine (the faster CPU GEMM, `real_size.matmul_rates`)."""
    from real_size import matmul_rates  # bench/ is the script's directory

    return max(matmul_rates(n, repeats).values())


def count_flops(fn) -> int:
    """FLOPs counted by torch's FlopCounterMode (matmuls, convolutions, attention)."""
    with FlopCounterMode(display=False) as counter:
        fn()
    return int(counter.get_total_flops())


@torch.no_grad()
def bench_config(name: str, model_cfg: dict, sizes: dict, batches: tuple[int, ...], repeats: int) -> dict:
    """Per-part and end-to-end latency, step sweep, FLOPs of one model configuration."""
    torch.manual_seed(0)
    model = FlowsModel.build(model_cfg).eval()
    model.encoder.check_inputs = False  # input validation is a host-side check, not model latency
    result = {"params": sum(p.numel() for p in model.parameters()), "d_model": model.encoder.d_model, "batches": {}}
    for B in batches:
        batch = synthetic_batch(B, **sizes)
        ctx = model.encode(batch)
        base = model.base(ctx, 0.0)
        cand = model.refine(base.anchors, base.slot, ctx, 1)

        def scoring_nms(ctx=ctx, base=base, cand=cand, batch=batch):
            conf, sel = model.score(cand, base.init_logit, ctx)
            return model.select(model.normalizer.denormalize(cand, batch["target_type"]), conf, sel)

        fns = {
            "encoder": lambda batch=batch: model.encode(batch),
            "prior": lambda ctx=ctx: model.base(ctx, 0.0),
            "field": lambda ctx=ctx, base=base: model.refine(base.anchors, base.slot, ctx, 1),
            "scoring_nms": scoring_nms,
        }
        fns.update({f"steps{n}": (lambda batch=batch, n=n: model.predict(batch, steps=n)) for n in STEPS})
        times = timed_interleaved(fns, repeats)
        best = {k: min(v) for k, v in times.items()}
        median = {k: statistics.median(v) for k, v in times.items()}
        parts = {k: best[k] for k in ("encoder", "prior", "field", "scoring_nms")}
        sweep = {str(n): best[f"steps{n}"] for n in STEPS}
        sum_parts = sum(parts.values())
        flops = count_flops(lambda batch=batch: model.predict(batch, steps=1))
        e2e = sweep["1"]
        result["batches"][str(B)] = {
            "ms_per_scene_parts": {k: v / B for k, v in parts.items()},
            "ms_per_scene_sum_of_parts": sum_parts / B,
            "ms_per_scene_by_steps": {k: v / B for k, v in sweep.items()},
            "ms_per_scene_median": {k: v / B for k, v in median.items()},
            "one_step_end_to_end_vs_sum_of_parts": e2e / sum_parts,
            "steps16_vs_steps1": sweep["16"] / e2e,
            "gflop_per_scene": flops / B / 1e9,
            "achieved_gflops": flops / (e2e * 1e-3) / 1e9,
        }
        print(f"[{name}] B={B}: e2e {e2e / B:.2f} ms/scene, parts {sum_parts / B:.2f} ms/scene", flush=True)
    return result


def real_size_child(name: str, repeats: int, with_profile: bool, batch: int = 16) -> dict:
    """Real-size latency of one config in this process (baseline or this checkout: whichever `flows` imports)."""
    from real_size import (  # bench/ is the script's directory
        RealSizeScenes,
        best_rates,
        checkout_path,
        keep_freed_memory_if_any,
        matmul_rates,
        minor_faults,
        op_table,
    )

    from flows.data.collate import collate_scenes

    heap = keep_freed_memory_if_any()  # as the `flows` command does at start (the baseline's code may lack it)
    cfg = to_dict(load_config(checkout_path(CONFIGS[name])))
    scenes = RealSizeScenes(int(cfg["data"]["max_agents"]), int(cfg["data"]["max_map"]))
    torch.manual_seed(0)
    model = FlowsModel.build(cfg["model"], scenes.normalization).eval()
    model.encoder.check_inputs = False  # input validation is a host-side check, not model latency
    samples = scenes.samples(batch, seed=1)
    big = collate_scenes(samples)
    singles = [collate_scenes([s]) for s in samples]
    rates = matmul_rates()
    with torch.no_grad():
        times = timed_interleaved({"b1": lambda: [model.predict(b) for b in singles], "b16": lambda: model.predict(big)},
                                  repeats)
        flops1 = sum(count_flops(lambda b=b: model.predict(b)) for b in singles)
        flops16 = count_flops(lambda: model.predict(big))
        faults = minor_faults()
        model.predict(big)
        faults = minor_faults() - faults
    rates = best_rates(rates, matmul_rates())
    mm = max(rates.values())  # fractions are of the faster CPU GEMM (the rate this machine can reach)
    best = {k: min(v) / batch for k, v in times.items()}
    out = {
        "batch": batch,
        "per_scene": {"agents": float(big["agent_mask"].sum(-1).float().mean()),
                      "map_segments": float(big["map_mask"].sum(-1).float().mean()),
                      "padded_tokens_fraction_b16": 1 - float(torch.cat([big["agent_mask"], big["map_mask"]], 1).float().mean())},
        "ms_per_scene_b1": best["b1"], "ms_per_scene_b16": best["b16"],
        "ms_per_scene_median": {k: statistics.median(v) / batch for k, v in times.items()},
        "b16_vs_b1": best["b16"] / best["b1"],
        "gflop_per_scene_b1": flops1 / batch / 1e9, "gflop_per_scene_b16": flops16 / batch / 1e9,
        "matmul_gflops_fp32_1024": mm,
        "matmul_gflops_fp32_1024_by_gemm": rates,
        # the useful work is the unpadded (batch-1) FLOPs: padded FLOPs are waste, not throughput
        "matmul_fraction_b16": flops1 / (best["b16"] * batch * 1e-3) / 1e9 / mm,
        "matmul_fraction_b1": flops1 / (best["b1"] * batch * 1e-3) / 1e9 / mm,
        "allocator": heap,
        "minor_page_faults_per_b16_pass": faults,
    }
    if with_profile:
        from torch.profiler import ProfilerActivity, profile

        with torch.no_grad(), profile(activities=[ProfilerActivity.CPU]) as prof:
            model.predict(big)
        out["profile_table_b16"] = op_table(prof)
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=20), flush=True)
        from counted_ops import counted_ops_alone

        with torch.no_grad():
            alone = counted_ops_alone(lambda: model.predict(big))
        out["counted_ops_alone_b16"] = {
            "ms_per_scene": alone["ms"] / batch,
            "gflop_per_scene": alone["flops"] / batch / 1e9,
            "calls": alone["calls"],
            "matmul_fraction": alone["flops"] / (alone["ms"] * 1e-3) / 1e9 / mm,
            "slowest": alone["slowest"],
        }
        out["compiled_b16"] = compiled_b16(model, big, flops1, mm, pairs=max(8, 4 * repeats))
    return out


def compiled_b16(model, big: dict, flops: int, mm: float, pairs: int) -> dict:
    """`inference.compile` (inductor, dynamic shapes, the encoder as `compile_encoder: auto` leaves it) against the
    same weights eagerly, at the batch `big`: ms per scene of each, timed pair by pair, the compile time, the largest
    difference of the outputs."""
    import copy

    from flows.model.compile import compile_model, inference_skip

    batch = big["agent_mask"].shape[0]
    compiled = copy.deepcopy(model)
    parts = compile_model(compiled, skip=inference_skip(compiled))
    with torch.no_grad():
        t0 = time.perf_counter()
        got = compiled.predict(big)  # dynamo traces, inductor builds the graphs
        compile_s = time.perf_counter() - t0
        want = model.predict(big)
        times = timed_interleaved({"eager": lambda: model.predict(big), "compiled": lambda: compiled.predict(big)},
                                  pairs)
    best = {k: min(v) / batch for k, v in times.items()}
    return {
        "parts_compiled": parts,
        "compile_and_first_pass_s": compile_s,
        "ms_per_scene": best["compiled"], "eager_ms_per_scene": best["eager"],
        "compiled_vs_eager": best["compiled"] / best["eager"],
        "median_pair_ratio": statistics.median(c / e for c, e in zip(times["compiled"], times["eager"], strict=True)),
        "matmul_fraction": flops / (best["compiled"] * batch * 1e-3) / 1e9 / mm,
        "max_abs_difference": {k: float((got[k] - want[k]).abs().max()) for k in ("trajectory", "score")},
    }


def real_size_ab(names: list[str], rounds: int, repeats: int, baseline_commit: str) -> dict:
    """Interleaved baseline / this checkout children of `real_size_child` for each config."""
    import subprocess
    import sys
    import tempfile

    from real_size import best_rates, export_baseline, git_head

    with tempfile.TemporaryDirectory(prefix="flows-bench-latency-") as tmp:
        base = export_baseline(baseline_commit, Path(tmp) / "baseline")
        runs: dict = {n: {"baseline": [], "current": []} for n in names}
        for name in names:
            for r in range(rounds):
                for which in ("baseline", "current"):
                    out = Path(tmp) / f"{name}-{which}-{r}.json"
                    cmd = [sys.executable, str(Path(__file__).resolve()), "--child-real", name, "--child-out", str(out),
                           "--repeats", str(repeats), "--threads", str(torch.get_num_threads())]
                    if which == "current" and r == rounds - 1:
                        cmd.append("--profile")
                    env = dict(os.environ)
                    if which == "baseline":
                        env["PYTHONPATH"] = base["pythonpath"]
                    proc = subprocess.run(cmd, cwd=base["root"] if which == "baseline" else ROOT, env=env,
                                          capture_output=True, text=True)
                    if proc.returncode != 0:
                        raise SystemExit(f"bench/latency.py: real-size {name} ({which}) failed:\n{proc.stderr[-4000:]}")
                    if "--profile" in cmd:
                        print(f"== torch.profiler, real-size {name} predict at batch 16 (this checkout)", flush=True)
                        print(proc.stdout, flush=True)
                    res = json.loads(out.read_text())
                    runs[name][which].append(res)
                    print(f"[real-size {name} {which} {r}] b1 {res['ms_per_scene_b1']:.1f} ms/scene, "
                          f"b16 {res['ms_per_scene_b16']:.1f} ms/scene", flush=True)
    report: dict = {"baseline_commit": base["commit"], "commit": git_head(), "rounds": rounds, "configs": {}}
    for name, both in runs.items():
        cur, bas = both["current"], both["baseline"]
        best = {w: {k: min(r[k] for r in rs) for k in ("ms_per_scene_b1", "ms_per_scene_b16")} for w, rs in both.items()}
        by_gemm = best_rates(*(r["matmul_gflops_fp32_1024_by_gemm"] for r in cur))
        mm = max(by_gemm.values())
        flops = cur[0]["gflop_per_scene_b1"]
        report["configs"][name] = {
            "per_scene": cur[0]["per_scene"],
            "ms_per_scene_b1": best["current"]["ms_per_scene_b1"],
            "ms_per_scene_b16": best["current"]["ms_per_scene_b16"],
            "b16_vs_b1": best["current"]["ms_per_scene_b16"] / best["current"]["ms_per_scene_b1"],
            "baseline_ms_per_scene_b1": best["baseline"]["ms_per_scene_b1"],
            "baseline_ms_per_scene_b16": best["baseline"]["ms_per_scene_b16"],
            "baseline_b16_vs_b1": best["baseline"]["ms_per_scene_b16"] / best["baseline"]["ms_per_scene_b1"],
            "speedup_b16": best["baseline"]["ms_per_scene_b16"] / best["current"]["ms_per_scene_b16"],
            "gflop_per_scene": flops,
            "gflop_per_scene_b16_padded": cur[0]["gflop_per_scene_b16"],
            "baseline_gflop_per_scene_b16_padded": bas[0]["gflop_per_scene_b16"],
            "matmul_gflops_fp32_1024": mm,
            "matmul_gflops_fp32_1024_by_gemm": by_gemm,
            "matmul_fraction_b16": flops / (best["current"]["ms_per_scene_b16"] * 1e-3) / mm,
            "baseline_matmul_fraction_b16": flops / (best["baseline"]["ms_per_scene_b16"] * 1e-3) / mm,
            "ms_per_scene_median": {"current": [r["ms_per_scene_median"] for r in cur],
                                    "baseline": [r["ms_per_scene_median"] for r in bas]},
            "allocator": {"current": cur[0].get("allocator"), "baseline": bas[0].get("allocator")},
            "minor_page_faults_per_b16_pass": {"current": [r.get("minor_page_faults_per_b16_pass") for r in cur],
                                               "baseline": [r.get("minor_page_faults_per_b16_pass") for r in bas]},
            "profile_table_b16": next((r["profile_table_b16"] for r in cur if "profile_table_b16" in r), None),
        }
        alone = next((r["counted_ops_alone_b16"] for r in cur if "counted_ops_alone_b16" in r), None)
        if alone is not None:
            # what the pass's FLOPs need at its own shapes, against the rest of the pass (no FLOP counted)
            b16 = best["current"]["ms_per_scene_b16"]
            alone["share_of_b16_pass"] = alone["ms_per_scene"] / b16
            alone["rest_of_b16_pass_ms_per_scene"] = b16 - alone["ms_per_scene"]
            report["configs"][name]["counted_ops_alone_b16"] = alone
        compiled = next((r["compiled_b16"] for r in cur if "compiled_b16" in r), None)
        if compiled is not None:  # the switch's figure beside the default (eager) path's, same child, pair by pair
            report["configs"][name]["compiled_b16"] = compiled
    return report


def merge_real_size(previous: dict | None, new: dict) -> dict:
    """`new`, plus the configs of `previous` it did not measure when both measured the same clean commit against
    the same baseline (one config rerun); otherwise `new` alone (figures of other code are never mixed in)."""
    same = (previous is not None and previous.get("commit") == new["commit"] and new["commit"].get("clean")
            and previous.get("baseline_commit") == new["baseline_commit"] and previous.get("rounds") == new["rounds"])
    if not same:
        return new
    return {**new, "configs": {**previous["configs"], **new["configs"]}}


def main() -> int:
    """Runs every configuration and writes bench/results/latency.json."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=4)
    parser.add_argument("--agents", type=int, default=64)
    parser.add_argument("--map", type=int, default=256)
    parser.add_argument("--points", type=int, default=20)
    parser.add_argument("--targets", type=int, default=8)
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "latency.json")
    parser.add_argument("--real-size", default="paper,demo", help="configs of the real-size A/B ('' skips it)")
    parser.add_argument("--real-rounds", type=int, default=2, help="interleaved baseline/current child pairs per config")
    parser.add_argument("--real-repeats", type=int, default=2, help="timed passes per child")
    parser.add_argument("--baseline-commit", default=None, help="code compared against (default: real_size.BASELINE_COMMIT)")
    parser.add_argument("--skip-synthetic", action="store_true",
                        help="only the real-size A/B (keeps the previous synthetic figures, and the previous real-size "
                             "configs not rerun when they measured the same clean commit)")
    # one thread: on the shared 2-core machine two threads spin-wait on each other (bench/train.py)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--child-real", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--child-out", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--profile", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.child_real:
        Path(args.child_out).write_text(json.dumps(real_size_child(args.child_real, args.repeats, args.profile)))
        return 0
    from real_size import BASELINE_COMMIT

    previous = json.loads(args.out.read_text()) if args.out.is_file() else {}
    if args.skip_synthetic:
        report = {k: v for k, v in previous.items() if k != "real_size"}
        if args.real_size:
            report["real_size"] = merge_real_size(
                previous.get("real_size"), real_size_ab(args.real_size.split(","), args.real_rounds, args.real_repeats,
                                                        args.baseline_commit or BASELINE_COMMIT))
        args.out.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(args.out, json.dumps(report, indent=2))
        print(json.dumps(report.get("real_size", {}), indent=2))
        return 0
    sizes = {"A": args.agents, "M": args.map, "P": args.points, "N": args.targets}
    report = {
        "machine": {"platform": platform.platform(), "torch": torch.__version__, "threads": torch.get_num_threads(),
                    "cpu_count": os.cpu_count(), "device": "cpu",
                    "note": "shared CPU (2 cores, other jobs running): timings are noisy; figures are the minimum over interleaved repeats (medians beside them)"},
        "scene_sizes": sizes,
        "matmul_gflops_fp32_1024": matmul_gflops(),
        "configs": {},
    }
    for name, path in CONFIGS.items():
        cfg = to_dict(load_config(path))
        # the demo model is cheap: more repeats make its minimum less load-dependent at little cost
        repeats = args.repeats * (3 if name == "demo" else 1)
        report["configs"][name] = bench_config(name, cfg["model"], sizes, (1, 16), repeats)
    report["matmul_gflops_fp32_1024_after"] = matmul_gflops()
    mm = max(report["matmul_gflops_fp32_1024"], report["matmul_gflops_fp32_1024_after"])
    summary = {}
    for name, res in report["configs"].items():
        b16 = res["batches"]["16"]
        summary[name] = {
            "one_step_vs_sum_of_parts_b1": res["batches"]["1"]["one_step_end_to_end_vs_sum_of_parts"],
            "one_step_vs_sum_of_parts_b16": b16["one_step_end_to_end_vs_sum_of_parts"],
            "target_le_1.15": b16["one_step_end_to_end_vs_sum_of_parts"] <= 1.15,
            "steps16_vs_steps1_b16": b16["steps16_vs_steps1"],
            "paper_steps16_vs_steps1": 9.5,
            "achieved_gflops_b16": b16["achieved_gflops"],
            "fraction_of_matmul_b16": b16["achieved_gflops"] / mm,
            "target_ge_0.25": b16["achieved_gflops"] / mm >= 0.25,
        }
    report["summary"] = summary
    if args.real_size:
        report["real_size"] = real_size_ab(args.real_size.split(","), args.real_rounds, args.real_repeats,
                                           args.baseline_commit or BASELINE_COMMIT)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out, json.dumps(report, indent=2))
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
