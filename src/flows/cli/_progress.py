"""Progress bars of the subcommands: a total and an ETA, on stderr, off with --no-progress or when stdout is not a terminal."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Iterable, Iterator
from typing import Any, TypeVar

T = TypeVar("T")

NO_PROGRESS_HELP = "no progress bar (it is off anyway when stdout is not a terminal)"


def add_no_progress(parser: argparse.ArgumentParser) -> None:
    """--no-progress on `parser`, unless it has one."""
    if "--no-progress" not in parser._option_string_actions:
        parser.add_argument("--no-progress", action="store_true", help=NO_PROGRESS_HELP)


def progress_enabled(args: argparse.Namespace) -> bool:
    """Bars are drawn only for a person watching: stdout a terminal and no --no-progress."""
    return not getattr(args, "no_progress", False) and sys.stdout.isatty()


def bar(args: argparse.Namespace, total: int | None, desc: str, unit: str = "scene") -> Any:
    """A tqdm bar on stderr (a no-op one when progress is off); `total` gives the percentage and the ETA."""
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, dynamic_ncols=True,
                disable=not progress_enabled(args), smoothing=0.1)


def counted(items: Iterable[T], progress: Any, size: Callable[[T], int] = lambda _: 1) -> Iterator[T]:
    """`items` unchanged; after the consumer is done with each one, the bar advances by `size(item)`."""
    for item in items:
        yield item
        progress.update(size(item))


def scenes_in_batch(batch: dict) -> int:
    """Scenes in a collated batch (its scenario ids)."""
    return len(batch.get("scenario_id", ())) or int(batch["target_mask"].shape[0])


def loader_bar(args: argparse.Namespace, loader: Any, desc: str) -> Iterator[dict]:
    """The batches of an evaluation loader, a bar counting its scenes (total: the loader's dataset)."""
    progress = bar(args, len(loader.dataset), desc)
    try:
        yield from counted(loader, progress, scenes_in_batch)
    finally:
        progress.close()


class ProgressLoader:
    """A loader wrapper that shows one bar per pass over it (analyses iterate a split several times)."""

    def __init__(self, loader: Any, args: argparse.Namespace, desc: str) -> None:
        self.loader, self.args, self.desc, self.passes = loader, args, desc, 0

    def __iter__(self) -> Iterator[dict]:
        self.passes += 1
        yield from loader_bar(self.args, self.loader, f"{self.desc} (pass {self.passes})" if self.passes > 1 else self.desc)

    def __len__(self) -> int:
        return len(self.loader)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.loader, name)  # dataset, batch_size, collate_fn ... of the wrapped loader


def tracker(args: argparse.Namespace) -> Callable[[Iterable, str], Iterable]:
    """`track(items, what)` for library loops: a loader counts its scenes, any other sized iterable its items."""

    def track(items: Iterable, what: str) -> Iterable:
        if hasattr(items, "dataset"):
            return loader_bar(args, items, what)
        return _sized(args, items, what)

    return track


def _sized(args: argparse.Namespace, items: Any, what: str) -> Iterator:
    progress = bar(args, len(items), what, unit="item")
    try:
        yield from counted(items, progress)
    finally:
        progress.close()
