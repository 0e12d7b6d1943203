"""`flows validate --ckpt C [--data SPLIT_DIR] [--json OUT]`: official WOMD metrics of a checkpoint on a split."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from flows.cli._common import device_arg, guarded, pick_device
from flows.io.atomic import atomic_write_text


def add_eval_args(p: argparse.ArgumentParser, default_split: str) -> None:
    """Arguments shared by validate and test."""
    p.add_argument("--ckpt", required=True, help="training, exported or ensemble checkpoint")
    p.add_argument("--data", default=None,
                   help=f"prepared split directory (default: the run config's data.root/{default_split})")
    p.add_argument("--json", default=None, help="write the metrics report here (breakdowns, by_object_type, by_horizon, average)")
    p.add_argument("--batch-size", type=int, default=None)
    p.add_argument("--num-workers", type=int, default=None)
    device_arg(p)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `validate` subcommand."""
    p = subparsers.add_parser("validate", help="WOMD metrics of a checkpoint on the validation split", description=__doc__)
    add_eval_args(p, "val")
    p.set_defaults(func=guarded("validate", lambda a: run_eval(a, "val")))


def default_split_dir(config: dict, split_key: str) -> Path:
    """data.root/<data.<split_key>_split> of a run config."""
    data = config.get("data") or {}
    if "root" not in data:
        raise FileNotFoundError("the checkpoint's config has no data.root: pass --data SPLIT_DIR")
    return Path(data["root"]) / str(data.get(f"{split_key}_split", split_key))


def write_json(obj: dict, path: str | os.PathLike) -> None:
    """JSON written atomically."""
    atomic_write_text(path, json.dumps(obj, indent=2))


def run_eval(args: argparse.Namespace, split_key: str) -> int:
    """Load, evaluate, print the table, write the JSON."""
    from data_prep.shards import read_manifest
    from flows.evaluation import eval_loader, evaluate_loader, load_predictor
    from flows.metrics.checks import MetricsError, require_ground_truth
    from flows.metrics.report import format_table

    predictor = load_predictor(args.ckpt, device=pick_device(args.device))
    data = Path(args.data) if args.data else default_split_dir(predictor.config, split_key)
    if (data / "manifest.json").is_file() and read_manifest(data).get("split") == "test":
        raise MetricsError(f"--data {data}: a test split (manifest.json says split 'test'): it has no ground truth; "
                           "use `flows predict` / `flows submit`")
    report = evaluate_loader(predictor, eval_loader(predictor, data, args.batch_size, args.num_workers))
    require_ground_truth(report, f"--data {data}")
    print(f"{args.ckpt} on {data}:\n{format_table(report)}")
    if args.json:
        write_json(report, args.json)
        print(f"metrics written to {args.json}")
    return 0
