"""`flows predict --ckpt C --data SPLIT_DIR|TFRECORD... --out P.npz`: global-frame predictions (docs/data_format.md)."""

from __future__ import annotations

import argparse
from pathlib import Path

from flows.cli._common import device_arg, guarded, pick_device, require_file


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `predict` subcommand."""
    from flows.cli._data import add_data_arg

    p = subparsers.add_parser("predict", help="write predictions of a checkpoint for a split (npz, global frame)",
                              description=__doc__)
    p.add_argument("--ckpt", required=True, help="training, exported or ensemble checkpoint")
    add_data_arg(p, "--data", "--scenarios", required=True)
    p.add_argument("--out", required=True, help="predictions .npz")
    p.add_argument("--batch-size", type=int, default=None, help="scenes per batch (default: the checkpoint config's data.eval_batch_size)")
    p.add_argument("--num-workers", type=int, default=None, help="data loader worker processes (default: the checkpoint config's data.num_workers)")
    device_arg(p)
    p.set_defaults(func=guarded("predict", _run))


def predict_source(args: argparse.Namespace, source, wanted: str = "val") -> dict:
    """Predictions of --ckpt for every scene of the data argument (prepared on the fly when TFRecords), with a bar."""
    from flows.cli._data import prepared_split
    from flows.cli._progress import loader_bar, progress_enabled
    from flows.evaluation import eval_loader, load_predictor, predict_loader

    predictor = load_predictor(args.ckpt, device=pick_device(args.device))
    with prepared_split(source, wanted, progress_enabled(args)) as data:
        loader = eval_loader(predictor, data, args.batch_size, args.num_workers)
        return predict_loader(predictor, loader_bar(args, loader, f"predict {Path(args.ckpt).name}"))


def _run(args: argparse.Namespace) -> int:
    from flows.cli._data import scenario_source

    require_file("--ckpt", args.ckpt, "checkpoint file")
    source = scenario_source(args.data, "--data")
    from flows.io.predictions import write_predictions

    pred = predict_source(args, source)
    write_predictions(args.out, pred["scenario_id"], pred["object_id"], pred["trajectory"], pred["score"])
    print(f"{len(pred['object_id'])} agents in {len(set(pred['scenario_id'].tolist()))} scenarios -> {args.out}")
    return 0
