"""`flows compare RUN_DIR... --out DIR`: each run's best validation metrics, its config differences from the
first run, wall time and steps (DIR/compare.md, DIR/compare.json) and the curves of val/mAP and the loss
against the step (DIR/curves.png). A sweep directory (with sweep.json) stands for all its runs."""

from __future__ import annotations

import argparse

from flows.cli._common import guarded


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `compare` subcommand."""
    p = subparsers.add_parser("compare", help="compare runs (or a sweep): best metrics, config differences, curves",
                              description=__doc__)
    p.add_argument("runs", nargs="+", metavar="RUN_DIR", help="run directories (config.yaml, logs/) or sweep directories")
    p.add_argument("--out", required=True, help="output directory")
    p.set_defaults(func=guarded("compare", _run))


def _run(args: argparse.Namespace) -> int:
    from flows.analysis.compare import compare

    paths = compare(args.runs, args.out)
    print((paths["markdown"]).read_text(), end="")
    for what, path in paths.items():
        print(f"{what}: {path}")
    return 0
