"""`flows profile --ckpt C [--data DIR] [--steps 1,2,4,8,16] [--batch-sizes 1,4,16] [--out DIR]`:
latency (ms/scene, ms/agent, FPS) and mAP against inference steps and batch sizes.

Writes DIR/profile.md (the table), DIR/profile.png (mAP on the left axis, ms/scene on the right)
and DIR/profile.json. mAP needs ground truth: it is measured on --data (default: the checkpoint
config's data.root/val, as `flows validate`); --latency-only skips it. When neither exists, latency
is measured on scenes made by `flows synth` + `flows prep` in a temporary directory and no mAP is
reported (synthetic scenes say nothing about the model's quality on its own data).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from flows.cli._common import device_arg, guarded, pick_device, require_file
from flows.io.atomic import atomic_write_text


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `profile` subcommand."""
    p = subparsers.add_parser("profile", help="latency and mAP vs inference steps and batch sizes (table, PNG, JSON)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ckpt", required=True, help="training, exported or ensemble checkpoint")
    from flows.cli._data import add_data_arg

    add_data_arg(p, "--data", "--scenarios", help_suffix="; with ground truth for mAP (default: the config's data.root/val)")
    p.add_argument("--steps", default="1,2,4,8,16", help="inference step counts (default 1,2,4,8,16)")
    p.add_argument("--batch-sizes", default="1,4,16", help="latency batch sizes (default 1,4,16)")
    p.add_argument("--max-scenes", type=int, default=None, help="use only the first N scenes of the split")
    p.add_argument("--latency-scenes", type=int, default=16, help="scenes timed per batch size and repeat (default 16)")
    p.add_argument("--warmup", type=int, default=2, help="untimed passes before timing (default 2)")
    p.add_argument("--repeats", type=int, default=3, help="timed passes over the latency scenes (default 3)")
    p.add_argument("--latency-only", action="store_true", help="time only (no mAP)")
    p.add_argument("--out", default=None, help="output directory (default: profile/ beside the checkpoint)")
    device_arg(p)
    p.set_defaults(func=guarded("profile", run))



def _data_source(args: argparse.Namespace, config: dict):
    """--data, else the config's data.root/val (relocated beside a moved run) when it is prepared, else None."""
    from flows.checkpoint.locations import data_split_dir
    from flows.cli._data import is_prepared_split, scenario_source

    if args.data:
        return scenario_source(args.data, "--data")
    try:
        data = data_split_dir(config, "val", args.ckpt)
    except FileNotFoundError:
        return None
    return scenario_source([str(data)], "--data") if is_prepared_split(data) else None


def run(args: argparse.Namespace) -> int:
    """Load, profile, print the table, write table/PNG/JSON."""
    from flows.evaluation import load_predictor
    from flows.profiling import format_profile_table, parse_int_list, plot_profile, profile, synthetic_split

    try:
        steps = parse_int_list(args.steps, "--steps")
        batch_sizes = parse_int_list(args.batch_sizes, "--batch-sizes")
    except ValueError as e:
        print(f"flows profile: error: {e}", file=sys.stderr)
        return 2
    for name, value in (("--max-scenes", args.max_scenes), ("--latency-scenes", args.latency_scenes), ("--repeats", args.repeats)):
        if value is not None and value < 1:
            print(f"flows profile: error: {name} must be >= 1 (got {value})", file=sys.stderr)
            return 2
    require_file("--ckpt", args.ckpt, "checkpoint file")
    from flows.cli._data import prepared_split, scenario_source
    from flows.cli._progress import progress_enabled, tracker

    if args.data:
        scenario_source(args.data, "--data")  # a bad --data is reported before the checkpoint is loaded
    predictor = load_predictor(args.ckpt, device=pick_device(args.device))
    source = _data_source(args, predictor.config)
    out = Path(args.out) if args.out else Path(args.ckpt).resolve().parent / "profile"
    out.mkdir(parents=True, exist_ok=True)
    kwargs = dict(steps=steps, batch_sizes=batch_sizes, max_scenes=args.max_scenes, warmup=args.warmup,
                  repeats=args.repeats, latency_scenes=args.latency_scenes, track=tracker(args))
    if source is None:
        print("flows profile: no --data and no prepared data.root/val in the checkpoint's config: "
              "latency on synthetic scenes (flows synth), no mAP", file=sys.stderr)
        with synthetic_split(max(args.latency_scenes, 4)) as split:
            result = profile(predictor, split, with_metrics=False, **kwargs)
        result.meta["data"] = "synthetic (flows synth, temporary)"
    else:
        with prepared_split(source, "val", progress_enabled(args)) as data:
            result = profile(predictor, data, with_metrics=not args.latency_only, **kwargs)
        result.meta["data"] = " ".join(source.given)
    table = format_profile_table(result)
    print(f"{args.ckpt} ({result.meta['kind']}) on {result.meta['data']}, device {result.meta['device']}:\n{table}")
    atomic_write_text(out / "profile.md", table + "\n")
    plot_profile(result, out / "profile.png")
    atomic_write_text(out / "profile.json", json.dumps(result.to_json(), indent=2) + "\n")
    print(f"written: {out / 'profile.md'}, {out / 'profile.png'}, {out / 'profile.json'}")
    return 0
