"""`flows test --ckpt C [--data SPLIT_DIR] [--json OUT]`: metrics on the held-out split (needs ground truth;
for the WOMD test split, which has none, use `flows predict` / `flows submit`)."""

from __future__ import annotations

import argparse

from flows.cli._common import guarded
from flows.cli.validate import add_eval_args, run_eval


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `test` subcommand."""
    p = subparsers.add_parser("test", help="WOMD metrics of a checkpoint on the test split (with ground truth)",
                              description=__doc__)
    add_eval_args(p, "test")
    p.set_defaults(func=guarded("test", lambda a: run_eval(a, "test")))
