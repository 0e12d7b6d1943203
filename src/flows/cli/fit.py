"""`flows fit --config C [overrides] [--resume PATH|last]`: train as configured."""

from __future__ import annotations

import argparse

from flows.cli._common import add_config_args, guarded


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `fit` subcommand."""
    p = subparsers.add_parser("fit", help="train a model from a config (Lightning; one to many GPUs/nodes)",
                              description=__doc__)
    add_config_args(p)
    p.add_argument("--resume", default=None, metavar="PATH|last",
                   help="continue exactly from a checkpoint, or 'last' (run.dir's checkpoints/last.ckpt, else the newest sibling run's)")
    p.set_defaults(func=guarded("fit", _run))


def _run(args: argparse.Namespace) -> int:
    from flows.config import load_config
    from flows.train import check_config_for_fit, fit

    cfg = load_config(args.config, args.overrides)
    check_config_for_fit(cfg)
    result = fit(cfg, resume=args.resume)
    _report(result)
    return 0


def _report(result) -> None:
    from lightning.pytorch.utilities.rank_zero import rank_zero_info

    lines = [f"run dir:      {result.run_dir}", f"last:         {result.last}"]
    if result.best:
        lines.append(f"best:         {result.best}")
    if result.export:
        lines.append(f"export:       {result.export}")
    if result.interrupted:
        lines.append(f"interrupted at step {result.global_step}; continue with --resume {result.last}")
    rank_zero_info("\n".join(lines))
