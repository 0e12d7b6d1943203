"""The `flows` command: one entry point, one module per subcommand in this package."""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys


def build_parser() -> argparse.ArgumentParser:
    """Collect every subcommand module of flows.cli (each defines `register(subparsers)`)."""
    parser = argparse.ArgumentParser(prog="flows", description="FlowS motion-prediction framework")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        if info.name.startswith("_"):
            continue
        module = importlib.import_module(f"{__name__}.{info.name}")
        register = getattr(module, "register", None)
        if register is not None:
            register(subparsers)
    _add_no_progress(subparsers)
    return parser


def _add_no_progress(subparsers: argparse._SubParsersAction) -> None:
    """--no-progress on every (sub)command: one switch for every progress bar."""
    from flows.cli._progress import add_no_progress

    for parser in subparsers.choices.values():
        add_no_progress(parser)
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                _add_no_progress(action)


def main(argv: list[str] | None = None) -> int:
    """Run the `flows` command line."""
    from flows.allocator import keep_freed_memory

    keep_freed_memory()  # before any tensor: freed blocks stay mapped for reuse (flows.allocator)
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 0 if args.command is None else 2
    try:
        result = args.func(args)
    except Exception as e:
        # every subcommand: an unusable input is one line and a non-zero status, never a traceback
        from flows.cli._common import expected_errors, report_error

        if isinstance(e, expected_errors()):
            return report_error(args.command, e)
        raise
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
