"""Helpers shared by the training and evaluation subcommands (not a subcommand itself)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from typing import Any


def add_config_args(parser: argparse.ArgumentParser, required: bool = True) -> None:
    """--config FILE and trailing dotlist overrides (`key.sub=value`, `group=option`)."""
    parser.add_argument("--config", required=required, help="config YAML (e.g. configs/demo.yaml)")
    parser.add_argument("overrides", nargs="*", metavar="KEY=VALUE",
                        help="dotlist overrides (trainer.max_steps=100) or group choices (trainer=cpu)")


def guarded(command: str, fn: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
    """Run `fn`; the expected failures (bad config, missing file, bad checkpoint) print one line and return 2."""
    from flows.checkpoint.errors import CheckpointError
    from flows.config import ConfigError

    def wrapper(args: argparse.Namespace) -> int:
        try:
            return int(fn(args) or 0)
        except (ConfigError, CheckpointError, FileNotFoundError) as e:
            print(f"flows {command}: error: {e}", file=sys.stderr)
            return 2

    return wrapper


def device_arg(parser: argparse.ArgumentParser) -> None:
    """--device (default: cuda when available, else cpu)."""
    parser.add_argument("--device", default=None, help="torch device (default: cuda if available, else cpu)")


def pick_device(name: str | None) -> Any:
    """The requested device, or cuda when present, else cpu."""
    import torch

    if name:
        return torch.device(name)
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def comma_list(kind: Callable[[str], Any], what: str) -> Callable[[str], list]:
    """An argparse `type` for comma-separated values of `kind` (`what` names them in the error)."""

    def parse(text: str) -> list:
        try:
            return [kind(v) for v in text.split(",") if v.strip()]
        except ValueError as e:
            raise argparse.ArgumentTypeError(f"expected comma-separated {what}, got {text!r}") from e

    return parse
