"""`flows synth`: write synthetic WOMD-format scenes (TFRecord files of Scenario protos)."""

from __future__ import annotations

import argparse
import sys
import time


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `synth` subcommand."""
    p = subparsers.add_parser(
        "synth",
        help="generate synthetic WOMD scenes as TFRecord files",
        description="Write N synthetic Scenario protos (intersections, signals, vehicles, pedestrians, "
        "cyclists; 91 steps at 10 Hz) to DIR/synth-XXXXX-of-0000K.tfrecord. Same arguments, same bytes.",
    )
    p.add_argument("--out", required=True, help="output directory (created if missing)")
    p.add_argument("--num-scenes", type=int, required=True, help="number of scenes")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--shards", type=int, default=1, help="number of output files (default 1)")
    p.add_argument("--workers", type=int, default=1, help="processes writing shards in parallel (default 1)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Generate and write the scenes; print a one-line summary."""
    from data_prep.synth.generate import write_synth

    if args.num_scenes < 1:
        print(f"flows synth: --num-scenes must be >= 1 (got {args.num_scenes})", file=sys.stderr)
        return 2
    if args.shards < 1 or args.shards > args.num_scenes:
        print(f"flows synth: --shards must be in 1..num-scenes (got {args.shards})", file=sys.stderr)
        return 2
    if args.workers < 1:
        print(f"flows synth: --workers must be >= 1 (got {args.workers})", file=sys.stderr)
        return 2
    if not 0 <= args.seed < 2**32:
        print(f"flows synth: --seed must be in 0 .. 2**32 - 1 (got {args.seed}; the scenario_id holds it in 8 hex digits)",
              file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    paths = write_synth(args.out, args.num_scenes, args.seed, args.shards, args.workers)
    dt = time.perf_counter() - t0
    print(f"wrote {args.num_scenes} scenes to {len(paths)} file(s) in {args.out} "
          f"({dt:.1f} s, {args.num_scenes / max(dt, 1e-9):.0f} scenes/s)")
    return 0
