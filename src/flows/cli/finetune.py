"""`flows finetune --from CKPT [--config C] [overrides]`: weights only (strict), new optimizer and schedule,
optional frozen parts (`finetune.freeze=[encoder,prior]`)."""

from __future__ import annotations

import argparse

from flows.cli._common import guarded


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `finetune` subcommand."""
    p = subparsers.add_parser("finetune", help="train further from another checkpoint's weights", description=__doc__)
    p.add_argument("--from", dest="source", required=True, help="training or exported checkpoint")
    p.add_argument("--config", default=None, help="config YAML (default: the source run's stored config)")
    p.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="dotlist overrides")
    p.set_defaults(func=guarded("finetune", _run))


def _run(args: argparse.Namespace) -> int:
    from flows.cli.fit import _report
    from flows.finetune import finetune

    _report(finetune(args.source, args.config, args.overrides))
    return 0
