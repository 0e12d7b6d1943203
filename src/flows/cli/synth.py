"""`flows synth`: write synthetic WOMD-format scenes (TFRecord files of Scenario protos);
`flows synth oracle`: the oracle predictor of such scenes (re-simulation, `data_prep.synth.oracle`)."""

from __future__ import annotations

import argparse
import json
import sys
import time


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `synth` subcommand (and its `oracle` subcommand)."""
    p = subparsers.add_parser(
        "synth",
        help="generate synthetic WOMD scenes as TFRecord files (`flows synth oracle`: their oracle predictions)",
        description="Write N synthetic Scenario protos (intersections, signals, vehicles, pedestrians, "
        "cyclists; 91 steps at 10 Hz) to DIR/synth-XXXXX-of-0000K.tfrecord. Same arguments, same bytes. "
        "`flows synth oracle --help`: the oracle predictor of synthetic scenes.",
    )
    p.add_argument("--out", default=None, help="output directory (created if missing; required)")
    p.add_argument("--num-scenes", type=int, default=None, help="number of scenes (required)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--shards", type=int, default=1, help="number of output files (default 1)")
    p.add_argument("--workers", type=int, default=1, help="processes writing shards in parallel (default 1)")
    p.set_defaults(func=run, synth_parser=p)
    sub = p.add_subparsers(dest="synth_command", metavar="{oracle}")
    o = sub.add_parser(
        "oracle",
        help="oracle predictions of synthetic scenes: re-simulate each M times, 6 modes per target",
        description="For every target of every synthetic scene (regenerated from the seed and index its "
        "scenario_id holds), re-simulate the scene M times from its state at the current step, re-drawing only "
        "the choices its history cannot reveal (turns, yellow-light choices, stop-sign waits, pedestrians' "
        "crossing choices and waits), and write 6 trajectories per target (k-medoids of the M futures, "
        "score = cluster mass) as a predictions npz for `flows metrics`. Same arguments, same bytes.",
    )
    o.add_argument("--scenarios", nargs="+", required=True, help="synthetic Scenario TFRecord files or quoted globs")
    o.add_argument("--samples", type=int, default=64, help="futures simulated per scene, M (default 64)")
    o.add_argument("--out", dest="oracle_out", required=True, help="predictions npz to write")
    o.add_argument("--seed", dest="oracle_seed", type=int, default=0, help="seed of the re-drawn choices (default 0)")
    o.add_argument("--workers", dest="oracle_workers", type=int, default=1, help="processes over scenes (default 1)")
    o.add_argument("--report", default=None, help="also write a JSON summary (spread of the futures, counts)")
    o.add_argument("--no-progress", action="store_true", help="no progress bar (it is off anyway when not a TTY)")
    o.set_defaults(func=run_oracle)


def run(args: argparse.Namespace) -> int:
    """Generate and write the scenes; print a one-line summary."""
    from data_prep.synth.generate import write_synth

    if args.out is None or args.num_scenes is None:
        args.synth_parser.error("--out and --num-scenes are required (or use `flows synth oracle`)")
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
    from flows.cli._progress import bar

    t0 = time.perf_counter()
    with bar(args, args.num_scenes, "synth") as progress:
        paths = write_synth(args.out, args.num_scenes, args.seed, args.shards, args.workers, on_scenes=progress.update)
    dt = time.perf_counter() - t0
    print(f"wrote {args.num_scenes} scenes to {len(paths)} file(s) in {args.out} "
          f"({dt:.1f} s, {args.num_scenes / max(dt, 1e-9):.0f} scenes/s)")
    return 0


def run_oracle(args: argparse.Namespace) -> int:
    """Oracle predictions of synthetic scenes -> predictions npz (and an optional JSON report)."""
    import numpy as np

    from data_prep.synth.oracle import OracleError, oracle_files
    from data_prep.tfrecord import TFRecordError
    from flows.cli._data import expand
    from flows.cli._progress import progress_enabled
    from flows.io.atomic import atomic_write_text
    from flows.io.predictions import write_predictions

    for name, value, low in (("--samples", args.samples, 1), ("--workers", args.oracle_workers, 1),
                             ("--seed", args.oracle_seed, 0)):
        if value < low:
            print(f"flows synth oracle: {name} must be >= {low} (got {value})", file=sys.stderr)
            return 2
    t0 = time.perf_counter()
    try:
        files = expand(args.scenarios)
        pred = oracle_files(files, args.samples, args.oracle_seed, args.oracle_workers,
                            progress=progress_enabled(args))
    except (OracleError, TFRecordError, ValueError, OSError) as err:
        print(f"flows synth oracle: error: {err}", file=sys.stderr)
        return 1
    if len(pred["object_id"]) == 0:
        print(f"flows synth oracle: error: no scenarios in {', '.join(files)}", file=sys.stderr)
        return 1
    write_predictions(args.oracle_out, pred["scenario_id"], pred["object_id"], pred["trajectory"], pred["score"])
    dt = time.perf_counter() - t0
    stats = pred["stats"]
    spread = float(np.mean(pred["spread"]))
    print(f"oracle: {len(pred['object_id'])} targets in {stats['scenes']} scenes, M = {args.samples} futures each, "
          f"mean spread at 8 s {spread:.3f} m ({dt:.1f} s, {dt / stats['scenes']:.2f} s/scene) -> {args.oracle_out}")
    if args.report:
        names = {1: "VEHICLE", 2: "PEDESTRIAN", 3: "CYCLIST"}
        by_type = {names.get(int(t), str(int(t))): float(np.mean(pred["spread"][pred["object_type"] == t]))
                   for t in np.unique(pred["object_type"])}
        report = {"files": files, "samples": args.samples, "seed": args.oracle_seed, "targets": len(pred["object_id"]),
                  **stats, "spread_8s_m": spread, "spread_8s_m_by_type": by_type, "seconds": round(dt, 2),
                  "seconds_per_scene": round(dt / stats["scenes"], 4)}
        atomic_write_text(args.report, json.dumps(report, indent=2))
    return 0
