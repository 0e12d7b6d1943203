"""`flows validate --ckpt C [--data SPLIT_DIR|TFRECORD...] [--json OUT]`: official WOMD metrics of a checkpoint on a split."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from flows.cli._common import device_arg, guarded, pick_device, require_file
from flows.io.atomic import atomic_write_text


def add_eval_args(p: argparse.ArgumentParser, default_split: str) -> None:
    """Arguments shared by validate and test."""
    from flows.cli._data import add_data_arg

    p.add_argument("--ckpt", required=True, help="training, exported or ensemble checkpoint")
    add_data_arg(p, "--data", "--scenarios",
                 help_suffix=f"; default: the run config's data.root/{default_split}, found beside the run if it moved")
    p.add_argument("--json", default=None, help="write the metrics report here (breakdowns, by_object_type, by_horizon, average)")
    p.add_argument("--batch-size", type=int, default=None, help="scenes per batch (default: the checkpoint config's data.eval_batch_size)")
    p.add_argument("--num-workers", type=int, default=None, help="data loader worker processes (default: the checkpoint config's data.num_workers)")
    device_arg(p)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `validate` subcommand."""
    p = subparsers.add_parser("validate", help="WOMD metrics of a checkpoint on the validation split", description=__doc__)
    add_eval_args(p, "val")
    p.set_defaults(func=guarded("validate", lambda a: run_eval(a, "val")))


def default_split_dir(config: dict, split_key: str, ckpt_path: str | os.PathLike | None = None) -> Path:
    """data.root/<data.<split_key>_split> of a run config (relocated beside the checkpoint's run when it moved)."""
    from flows.checkpoint.locations import data_split_dir

    return data_split_dir(config, split_key, ckpt_path)


def write_json(obj: dict, path: str | os.PathLike) -> None:
    """JSON written atomically."""
    atomic_write_text(path, json.dumps(obj, indent=2))


def run_eval(args: argparse.Namespace, split_key: str) -> int:
    """Load, evaluate, print the table, write the JSON."""
    from flows.cli._data import prepared_split, scenario_source
    from flows.cli._progress import loader_bar, progress_enabled

    require_file("--ckpt", args.ckpt, "checkpoint file")  # before torch is imported: a typo is reported at once
    source = scenario_source(args.data, "--data") if args.data else None
    from data_prep.shards import read_manifest
    from flows.evaluation import eval_loader, evaluate_loader, load_predictor
    from flows.metrics.checks import MetricsError, require_ground_truth
    from flows.metrics.report import format_table

    predictor = load_predictor(args.ckpt, device=pick_device(args.device))
    if source is None:
        source = scenario_source([str(default_split_dir(predictor.config, split_key, args.ckpt))], "--data")
    with prepared_split(source, "val", progress_enabled(args)) as data:
        if read_manifest(data).get("split") == "test":
            raise MetricsError(f"{source.describe()}: a test split (no ground truth); use `flows predict` / `flows submit`")
        loader = eval_loader(predictor, data, args.batch_size, args.num_workers)
        report = evaluate_loader(predictor, loader_bar(args, loader, f"{args.command} {Path(args.ckpt).name}"))
    require_ground_truth(report, source.describe())
    print(f"{args.ckpt} on {' '.join(source.given)}:\n{format_table(report)}")
    if args.json:
        write_json(report, args.json)
        print(f"metrics written to {args.json}")
    return 0
