"""One-shot GPU benchmark of the paper config (issue 16): inference, the paper's protocol, bf16 training, ensembles.

Run (one GPU, under 5 minutes): .venv/bin/python bench/gpu.py [--data DIR/val]. Writes
bench/results/gpu.json and prints it. Parts, each timed after device synchronisation:
- inference: `FlowsModel.predict` (one step) in ms/scene at batch 1 and 64, fp32 and bf16
  (autocast), eager, compiled (torch.compile inductor, dynamic shapes) and CUDA graphs
  (torch.compile mode "reduce-overhead", static shapes, CUDA only);
- protocol: the paper's evaluation protocol, the whole prepared validation split at batch 64 with
  its DataLoader (data loading included), seconds per scene, in fp32 eager and in the fastest
  inference mode measured at batch 64 (target: at most 6.6 ms/scene, half the paper's 13.25 on an A100);
- training: full training steps/s (teacher, optimiser, EMA) under bf16-mixed autocast at the paper's
  batch per GPU (30);
- ensemble: stacked (StackedMembers, one pass) vs sequential members of 2, 4 and 6, ms/scene at batch 64.
Without --data, the validation split is the real WOMD sample (../shared/womd_sample) prepared
`--val-scenes` times (bench/real_size.py). Weights are random (timing only). `--device cpu` with a
tiny config (`--config configs/demo.yaml --batch-sizes 1,4 ...`) is the tested path; on CPU there
are no CUDA graphs. Order: eager inference (always), the fp32 eager protocol, training, ensembles,
then the compiled modes and the fastest mode's protocol; parts (and compiled cells) that would start
past `--budget-s` are skipped and say so.
"""

from __future__ import annotations

import argparse
import copy
import json
import platform
import statistics
import tempfile
import time
from pathlib import Path

import torch

from flows.io.atomic import atomic_write_text

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "configs" / "experiment" / "flows_womd.yaml"
RESULTS = ROOT / "bench" / "results" / "gpu.json"
PROTOCOL_TARGET_MS = 6.6  # issue 16: half the paper's 13.25 ms/scene (A100)


def sync(device: torch.device) -> None:
    """Wait for the device's queued work (no-op on CPU)."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed_ms(fn, device: torch.device, repeats: int, warmup: int) -> float:
    """Median wall ms of fn() after `warmup` calls, each call synchronised."""
    for _ in range(warmup):
        fn()
    sync(device)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        sync(device)
        times.append((time.perf_counter() - t) * 1e3)
    return statistics.median(times)


def autocast(device: torch.device, dtype: str):
    """bf16 autocast context, or a no-op for fp32."""
    if dtype == "bf16":
        return torch.autocast(device_type=device.type, dtype=torch.bfloat16)
    return torch.autocast(device_type=device.type, enabled=False)


class Budget:
    """Seconds left of the run's budget; parts that would start past it are skipped."""

    def __init__(self, seconds: float) -> None:
        self.end = time.perf_counter() + seconds

    def left(self) -> float:
        """Seconds left."""
        return self.end - time.perf_counter()

    def skip(self, out: dict, key: str, need_s: float = 0.0) -> bool:
        """True (and out[key] says why) when fewer than need_s seconds are left."""
        if self.left() < need_s:
            out[key] = {"skipped": f"time budget (left {self.left():.0f} s, needs ~{need_s:.0f} s)"}
            return True
        return False


def prepare_val(out: Path, scenes: int) -> Path:
    """The real WOMD sample prepared `scenes` times as a val split (bench/real_size.py)."""
    from real_size import prepare_real_split  # bench/ is the script's directory

    return prepare_real_split(out, "val", copies=scenes)


def batches_of(dataset, size: int, count: int, device: torch.device) -> list[dict]:
    """`count` batches of `size` scenes of the split (cyclically), on device."""
    from flows.data.collate import collate_scenes
    from flows.evaluation import to_device

    n = len(dataset)
    return [to_device(collate_scenes([dataset[(j * size + i) % n] for i in range(size)]), device) for j in range(count)]


def in_mode(model, mode: str):
    """The model as `mode` runs it: itself ('eager'), or a compiled copy ('compiled': dynamic shapes;
    'cudagraphs': static shapes, one graph and one CUDA graph per batch size)."""
    from flows.model.compile import compile_model

    if mode == "eager":
        return model
    m = copy.deepcopy(model)
    torch._dynamo.reset()
    if mode == "compiled":
        compile_model(m)
    else:
        m.encoder.pack_tokens = False
        compile_model(m, dynamic=False, mode="reduce-overhead")
    return m


def inference(model, device, batches: dict[int, dict], dtypes, modes, repeats: int, warmup: int,
              budget: Budget | None) -> dict:
    """ms/scene of predict per dtype, mode and batch size (budget None: every cell runs).

    A compiled mode compiles again for each autocast state and, with static shapes, each batch
    size, so the budget is checked before every cell: a run overruns it by one cell at most."""
    out: dict = {}
    for mode in modes:
        if mode == "cudagraphs" and device.type != "cuda":
            out[mode] = {"skipped": "CUDA graphs apply on CUDA only"}
            continue
        if budget is not None and budget.skip(out, mode, 30.0):
            continue
        m = in_mode(model, mode)
        res: dict = {}
        for dtype in dtypes:
            res[dtype] = {}
            for B, batch in batches.items():
                if budget is not None and budget.skip(res[dtype], str(B), 15.0):
                    continue
                t0 = time.perf_counter()
                with autocast(device, dtype):
                    ms = timed_ms(lambda m=m, batch=batch: m.predict(batch), device, repeats, warmup)
                res[dtype][str(B)] = {"ms_per_scene": ms / B, "ms_per_batch": ms,
                                      "wall_s_with_warmup": round(time.perf_counter() - t0, 1)}
                print(f"inference {mode} {dtype} B={B}: {ms / B:.3f} ms/scene", flush=True)
        out[mode] = res
    return out


def protocol(model, device, dataset, batch_size: int, num_workers: int, dtype: str) -> dict:
    """The whole split at `batch_size` through its DataLoader (loading included): seconds and ms per scene."""
    from torch.utils.data import DataLoader

    from flows.data.collate import collate_scenes
    from flows.evaluation import to_device

    loader = DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=num_workers,
                        collate_fn=collate_scenes, pin_memory=device.type == "cuda",
                        persistent_workers=False)
    # warm-up on one batch (kernels, allocator), not counted
    with torch.no_grad(), autocast(device, dtype):
        model.predict(to_device(next(iter(loader)), device))
    sync(device)
    t = time.perf_counter()
    scenes = 0
    with torch.no_grad(), autocast(device, dtype):
        for batch in loader:
            model.predict(to_device(batch, device))
            scenes += int(batch["target_mask"].shape[0])
    sync(device)
    seconds = time.perf_counter() - t
    return {"scenes": scenes, "batch_size": batch_size, "num_workers": num_workers, "dtype": dtype,
            "seconds": seconds, "seconds_per_scene": seconds / scenes, "ms_per_scene": 1e3 * seconds / scenes,
            "target_ms_per_scene": PROTOCOL_TARGET_MS, "meets_target": 1e3 * seconds / scenes <= PROTOCOL_TARGET_MS}


def training(cfg, normalization, device, dataset, batch_size: int, steps: int, warmup: int) -> dict:
    """Full training steps/s under bf16-mixed autocast (fp32 weights, as Lightning's bf16-mixed)."""
    from omegaconf import OmegaConf

    from flows.model.ema import ema_update
    from flows.train import build_module

    if cfg.optim.get("total_steps") is None:  # no Trainer to take the schedule's length from: the timed steps'
        cfg = OmegaConf.merge(cfg, {"optim": {"total_steps": warmup + steps}})
    torch.manual_seed(0)
    module = build_module(cfg, normalization).to(device)
    module.train()
    opt = module.configure_optimizers()["optimizer"]
    batches = batches_of(dataset, batch_size, 2, device)

    def step(i: int) -> None:
        module.ema_model.eval()
        with autocast(device, "bf16"):
            losses = module.objective(module.model, batches[i % 2], teacher=module.ema_model, tau=0.0)
        losses["total"].backward()
        opt.step()
        opt.zero_grad(set_to_none=True)
        ema_update(module.ema_model, module.model, 0.999)

    for i in range(warmup):
        step(i)
    sync(device)
    t = time.perf_counter()
    for i in range(steps):
        step(i)
    sync(device)
    dt = (time.perf_counter() - t) / steps
    peak = torch.cuda.max_memory_allocated(device) / 2**20 if device.type == "cuda" else None
    return {"precision": "bf16-mixed", "batch_size": batch_size, "steps": steps, "steps_per_s": 1 / dt,
            "scenes_per_s": batch_size / dt, "step_ms": 1e3 * dt, "peak_allocated_mb": peak}


def ensembles(model, device, batch: dict, members: list[int], repeats: int, warmup: int) -> dict:
    """Stacked (one pass) vs sequential members: ms/scene at the batch's size."""
    from flows.ensemble.stacked import StackedMembers, member_candidates

    B = int(batch["target_mask"].shape[0])
    out = {}
    for M in members:
        models = []
        for i in range(M):
            m = copy.deepcopy(model)
            torch.manual_seed(100 + i)
            with torch.no_grad():
                for p in m.parameters():
                    p.add_(torch.randn_like(p) * 1e-3)  # distinct members
            models.append(m.eval())
        stacked = StackedMembers(models).to(device).eval()
        seq = timed_ms(lambda models=models: [member_candidates(m, batch) for m in models], device, repeats, warmup)
        st = timed_ms(lambda stacked=stacked: stacked(batch), device, repeats, warmup)
        out[str(M)] = {"sequential_ms_per_scene": seq / B, "stacked_ms_per_scene": st / B, "stacked_vs_sequential": st / seq}
        print(f"ensemble M={M}: sequential {seq / B:.3f}, stacked {st / B:.3f} ms/scene", flush=True)
    return {"batch_size": B, "members": out}


def main() -> int:
    """Run every part within the budget and write the JSON."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--config", default=str(PAPER))
    p.add_argument("--override", action="append", default=[], help="config override KEY=VALUE (repeatable)")
    p.add_argument("--data", default=None, help="prepared validation split (default: the real sample prepared --val-scenes times)")
    p.add_argument("--val-scenes", type=int, default=1024)
    p.add_argument("--batch-sizes", default="1,64")
    p.add_argument("--protocol-batch-size", type=int, default=64)
    p.add_argument("--num-workers", type=int, default=4)
    p.add_argument("--train-batch-size", type=int, default=30, help="the paper's batch per GPU")
    p.add_argument("--train-steps", type=int, default=10)
    p.add_argument("--members", default="2,4,6")
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--no-compile", action="store_true", help="skip the compiled and CUDA-graph modes")
    p.add_argument("--budget-s", type=float, default=280.0, help="parts that would start past this are skipped")
    p.add_argument("--out", type=Path, default=RESULTS)
    p.add_argument("--commit", default=None,
                   help="the commit this tree is, where it travelled without .git (bench/gpu_kit.sh device)")
    args = p.parse_args()
    start = time.perf_counter()
    budget = Budget(args.budget_s)
    device = torch.device(args.device)
    if device.type == "cuda":
        torch.backends.cuda.matmul.allow_tf32 = False  # fp32 means fp32
        torch.backends.cudnn.allow_tf32 = False
    from real_size import git_head

    from flows.config.compose import load_config
    from flows.data.dataset import SceneDataset
    from flows.train import build_module

    cfg = load_config(args.config, args.override)
    sizes = [int(x) for x in args.batch_sizes.split(",")]
    report: dict = {
        "benchmark": "gpu", "config": args.config, "overrides": args.override,
        "commit": git_head() if args.commit is None else {"commit": args.commit, "clean": True,
                                                          "source": "--commit (a clean checkout's HEAD, sent without .git)"},
        "machine": {"platform": platform.platform(), "torch": torch.__version__, "device": str(device),
                    "device_name": torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor(),
                    "cuda": torch.version.cuda, "threads": torch.get_num_threads()},
        "targets": {"protocol_ms_per_scene_max": PROTOCOL_TARGET_MS},
    }
    with tempfile.TemporaryDirectory(prefix="flows-bench-gpu-") as tmp:
        split = Path(args.data) if args.data else prepare_val(Path(tmp) / "data", args.val_scenes)
        dataset = SceneDataset(split, int(cfg.data.max_agents), int(cfg.data.max_map))
        normalization = dataset.manifest.get("normalization")
        torch.manual_seed(0)
        module = build_module(cfg, normalization).to(device).eval()
        model = module.eval_model()
        model.encoder.check_inputs = False
        report["data"] = {"split": str(split) if args.data else f"real WOMD sample prepared {args.val_scenes}x",
                          "scenes": len(dataset)}
        report["parameters"] = sum(p.numel() for p in model.parameters())
        batches = {B: batches_of(dataset, B, 1, device)[0] for B in sizes}
        dtypes = ("fp32", "bf16")

        def run_protocol(label: str, mode: str, dtype: str) -> None:
            if budget.skip(report["protocol"], label, 20.0):
                return
            m = in_mode(model, mode)
            report["protocol"][label] = {"mode": mode, **protocol(m, device, dataset, args.protocol_batch_size,
                                                                   args.num_workers, dtype)}
            print(f"protocol {label} ({mode}, {dtype}): {report['protocol'][label]['ms_per_scene']:.3f} ms/scene", flush=True)

        # the cheap parts first, the compiled modes (minutes of compilation each) last: a slow
        # compiler costs the compiled figures, never the others
        report["inference"] = inference(model, device, batches, dtypes, ["eager"], args.repeats, args.warmup, None)
        report["protocol"] = {}
        run_protocol("fp32_eager", "eager", "fp32")
        if not budget.skip(report, "training", 30.0):
            report["training"] = training(cfg, normalization, device, dataset, args.train_batch_size,
                                          args.train_steps, min(args.warmup, 2))
            print(f"training bf16-mixed: {report['training']['steps_per_s']:.2f} steps/s", flush=True)
        if not budget.skip(report, "ensemble", 30.0):
            report["ensemble"] = ensembles(model, device, batches[max(sizes)], [int(m) for m in args.members.split(",")],
                                           max(2, args.repeats // 2), 1)
        if not args.no_compile:
            report["inference"].update(inference(model, device, batches, dtypes, ["compiled", "cudagraphs"],
                                                 args.repeats, args.warmup, budget))
        cells = [(mode, dtype) for mode, r in report["inference"].items() if "skipped" not in r for dtype in r
                 if "ms_per_scene" in r[dtype].get(str(max(sizes)), {})]
        best = min(cells, key=lambda md: report["inference"][md[0]][md[1]][str(max(sizes))]["ms_per_scene"])
        run_protocol("fastest", *best)
    # the batch-1 latency beside the protocol (eager inference always runs)
    report["batch1_ms_per_scene_fp32_eager"] = report["inference"]["eager"]["fp32"][str(min(sizes))]["ms_per_scene"]
    report["wall_s"] = round(time.perf_counter() - start, 1)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out, json.dumps(report, indent=1) + "\n")
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
