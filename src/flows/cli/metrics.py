"""`flows metrics --scenarios SPLIT_DIR|TFRECORD... --predictions P.npz [--json OUT]`: official WOMD metrics of a
predictions npz against a prepared split (its shards hold the ground truth) or the scenario TFRecords."""

from __future__ import annotations

import argparse
import json
import sys


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `metrics` subcommand."""
    from flows.cli._data import add_data_arg

    p = subparsers.add_parser("metrics", help="WOMD metrics of a predictions file (official rules)", description=__doc__)
    add_data_arg(p, "--scenarios", "--data", required=True, help_suffix="; val-style: with ground truth")
    p.add_argument("--predictions", required=True, help="predictions npz (scenario_id, object_id, trajectory, score)")
    p.add_argument("--json", default=None, help="write the report (breakdowns, averages) to this JSON file")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Compute, print the table, optionally write the JSON; exit code 1 on invalid input."""
    from data_prep.shards import ShardError
    from data_prep.tfrecord import TFRecordError
    from flows.cli._data import count_scenes, scenario_source
    from flows.cli._progress import bar
    from flows.io.atomic import atomic_write
    from flows.io.predictions import PredictionsError, read_predictions
    from flows.metrics.evaluate import evaluate_scenarios, evaluate_split, json_safe
    from flows.metrics.report import format_table

    try:
        source = scenario_source(args.scenarios, "--scenarios")
        pred = read_predictions(args.predictions)
        progress = bar(args, count_scenes(source), "metrics")
        with progress:
            if source.split_dir is not None:
                report = evaluate_split(pred, source.split_dir, source=args.predictions, on_scenes=progress.update)
            else:
                report = evaluate_scenarios(source.files, pred, source=args.predictions, on_scenes=progress.update)
    except (PredictionsError, TFRecordError, ShardError, ValueError, OSError) as err:
        print(f"flows metrics: error: {err}", file=sys.stderr)
        return 1
    print(format_table(report))
    if args.json:
        with atomic_write(args.json) as handle:
            handle.write(json.dumps(json_safe(report), indent=2).encode())
        print(f"wrote {args.json}")
    return 0
