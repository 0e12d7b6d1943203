"""`flows predict --ckpt C --data SPLIT_DIR --out P.npz`: global-frame predictions (contracts §6 npz)."""

from __future__ import annotations

import argparse

from flows.cli._common import device_arg, guarded, pick_device


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `predict` subcommand."""
    p = subparsers.add_parser("predict", help="write predictions of a checkpoint for a split (npz, global frame)",
                              description=__doc__)
    p.add_argument("--ckpt", required=True, help="training, exported or ensemble checkpoint")
    p.add_argument("--data", required=True, help="prepared split directory")
    p.add_argument("--out", required=True, help="predictions .npz")
    p.add_argument("--batch-size", type=int, default=None)
    p.add_argument("--num-workers", type=int, default=None)
    device_arg(p)
    p.set_defaults(func=guarded("predict", _run))


def _run(args: argparse.Namespace) -> int:
    from flows.evaluation import predict_split
    from flows.io.predictions import write_predictions

    pred = predict_split(args.ckpt, args.data, device=pick_device(args.device), batch_size=args.batch_size,
                         num_workers=args.num_workers)
    write_predictions(args.out, pred["scenario_id"], pred["object_id"], pred["trajectory"], pred["score"])
    print(f"{len(pred['object_id'])} agents in {len(set(pred['scenario_id'].tolist()))} scenarios -> {args.out}")
    return 0
