"""`flows finetune --from CKPT [--config C] [overrides]`: weights only (strict), new optimizer and schedule,
optional frozen parts (`finetune.freeze=[encoder,prior]`)."""

from __future__ import annotations

import argparse

from flows.cli._common import add_print_config_arg, guarded, print_config


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `finetune` subcommand."""
    p = subparsers.add_parser("finetune", help="train further from another checkpoint's weights", description=__doc__)
    p.add_argument("--from", dest="source", required=True, help="training or exported checkpoint")
    p.add_argument("--config", default=None, help="config YAML (default: the source run's stored config)")
    p.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="dotlist overrides")
    p.add_argument("--overwrite", action="store_true",
                   help="start afresh in a run.dir that already holds a run (its checkpoints, exports and config are deleted)")
    add_print_config_arg(p)
    p.set_defaults(func=guarded("finetune", _run))


def _run(args: argparse.Namespace) -> int:
    from flows.cli._common import require_file

    overrides = [*args.overrides, *(["callbacks.progress_bar=false"] if args.no_progress else [])]
    require_file("--from", args.source, "checkpoint file")
    if args.config is not None:
        from flows.config.checks import check_values
        from flows.config.compose import compose_config, resolve

        # a bad key or value is reported before torch is imported (the stored config needs the checkpoint)
        check_values(resolve(compose_config(args.config, overrides)))
    from flows.cli.fit import _report
    from flows.finetune import finetune, finetune_run_config

    if args.print_config:
        print_config(finetune_run_config(args.source, args.config, overrides))
        return 0
    result = finetune(args.source, args.config, overrides, overwrite=args.overwrite)
    _report(result)
    return 128 + result.signal if result.interrupted and result.signal else 0
