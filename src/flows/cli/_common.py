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
    add_print_config_arg(parser)


def add_print_config_arg(parser: argparse.ArgumentParser) -> None:
    """--print-config: print the resolved config (YAML) and exit."""
    parser.add_argument("--print-config", action="store_true", help="print the resolved config (YAML) and exit")


def print_config(cfg: Any) -> None:
    """The resolved config as YAML on stdout."""
    from omegaconf import OmegaConf

    print(OmegaConf.to_yaml(cfg, resolve=True), end="")


# Where each "this input cannot be used" error is defined (module, class).
EXPECTED_ERRORS = (
    ("flows.config.errors", "ConfigError"), ("flows.checkpoint.errors", "CheckpointError"),
    ("data_prep.shards", "ShardError"), ("data_prep.tfrecord", "TFRecordError"), ("data_prep.prep", "PrepError"),
    ("data_prep.scenario_features", "SceneError"), ("flows.io.predictions", "PredictionsError"),
    ("flows.metrics.checks", "MetricsError"), ("flows.train", "RunError"),
    ("flows.callbacks.finite_loss", "NonFiniteLossError"),
)


def expected_errors() -> tuple[type[BaseException], ...]:
    """Errors that mean "this input cannot be used" (reported as one line, not a traceback).

    Only the modules already imported are asked: an error can only come from a module that ran, and
    importing the others (torch, Lightning) would make a typo in an override take seconds to report.
    """
    found = [getattr(sys.modules[module], name) for module, name in EXPECTED_ERRORS if module in sys.modules]
    # OSError: a missing file, a read-only or full disk, a file where a directory was expected ...
    return (*found, OSError)


def report_error(command: str, error: BaseException) -> int:
    """Print `flows COMMAND: error: ...` on stderr; the exit status of an expected failure (2)."""
    print(f"flows {command}: error: {error}", file=sys.stderr)
    return 2


def guarded(command: str, fn: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
    """Run `fn`; the expected failures (bad config, data, checkpoint, missing file) print one line and return 2."""

    def wrapper(args: argparse.Namespace) -> int:
        try:
            return int(fn(args) or 0)
        except Exception as e:
            if isinstance(e, expected_errors()):
                return report_error(command, e)
            raise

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


def require_file(flag: str, path: str | None, noun: str = "file") -> None:
    """FileNotFoundError naming the flag when `path` is not a file (checked before any heavy import)."""
    import os

    if path is not None and not os.path.isfile(path):
        what = f"a directory, expected a {noun}" if os.path.isdir(path) else f"no such {noun}"
        raise FileNotFoundError(f"{flag} {path}: {what}")
