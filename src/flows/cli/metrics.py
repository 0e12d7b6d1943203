"""`flows metrics`: official WOMD metrics of a predictions npz against scenario TFRecords."""

from __future__ import annotations

import argparse
import json
import sys


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `metrics` subcommand."""
    p = subparsers.add_parser("metrics", help="WOMD metrics of a predictions file (official rules)")
    p.add_argument("--scenarios", nargs="+", required=True, help="Scenario TFRecord files (val-style)")
    p.add_argument("--predictions", required=True, help="predictions npz (scenario_id, object_id, trajectory, score)")
    p.add_argument("--json", default=None, help="write the report (breakdowns, averages) to this JSON file")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Compute, print the table, optionally write the JSON; exit code 1 on invalid input."""
    from data_prep.tfrecord import TFRecordError
    from flows.io.atomic import atomic_write
    from flows.io.predictions import PredictionsError, read_predictions
    from flows.metrics.evaluate import evaluate_scenarios, json_safe
    from flows.metrics.report import format_table

    try:
        pred = read_predictions(args.predictions)
        report = evaluate_scenarios(args.scenarios, pred, source=args.predictions)
    except (PredictionsError, TFRecordError, ValueError, OSError) as err:
        print(f"flows metrics: error: {err}", file=sys.stderr)
        return 1
    print(format_table(report))
    if args.json:
        with atomic_write(args.json) as handle:
            handle.write(json.dumps(json_safe(report), indent=2).encode())
        print(f"wrote {args.json}")
    return 0
