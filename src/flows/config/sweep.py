"""A sweep's grid from dotlist overrides: every `key=v1,v2,...` is an axis, the rest are fixed.

Commas inside brackets, braces or quotes do not split (`finetune.freeze=[encoder,prior]` is one
value; `finetune.freeze=[encoder],[prior]` is two). Runs are the cartesian product of the axes in
the order given, the first axis varying slowest (Hydra's basic sweeper does the same).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass

from flows.config.errors import ConfigError

_OPEN = {"[": "]", "{": "}", "(": ")"}


def split_values(text: str, where: str = "") -> list[str]:
    """Top-level comma-separated parts of `text` (brackets, braces, parentheses and quotes kept whole)."""
    parts, depth, quote, start = [], [], None, 0
    for i, ch in enumerate(text):
        if quote:
            quote = None if ch == quote else quote
        elif ch in "'\"":
            quote = ch
        elif ch in _OPEN:
            depth.append(_OPEN[ch])
        elif depth and ch == depth[-1]:
            depth.pop()
        elif ch == "," and not depth:
            parts.append(text[start:i])
            start = i + 1
    if depth or quote:
        raise ConfigError(f"override '{where or text}': unbalanced brackets or quotes")
    parts.append(text[start:])
    if any(p == "" for p in parts):
        raise ConfigError(f"override '{where or text}': an empty value in the comma-separated list")
    return parts


@dataclass
class Grid:
    """The fixed overrides and the swept axes (key, values) of a sweep."""

    fixed: list[str]
    axes: list[tuple[str, list[str]]]

    def runs(self) -> list[list[str]]:
        """Each run's overrides: the fixed ones, then one `key=value` per axis (grid order)."""
        keys = [k for k, _ in self.axes]
        return [[*self.fixed, *(f"{k}={v}" for k, v in zip(keys, combo, strict=True))]
                for combo in itertools.product(*(values for _, values in self.axes))]

    def values(self) -> list[dict[str, str]]:
        """Each run's swept values {key: value}, in the order of `runs`."""
        keys = [k for k, _ in self.axes]
        return [dict(zip(keys, combo, strict=True)) for combo in itertools.product(*(v for _, v in self.axes))]


def parse_grid(overrides: Sequence[str]) -> Grid:
    """Split `overrides` into fixed ones and sweep axes (a key given twice, or `run.dir` swept, is refused)."""
    fixed: list[str] = []
    axes: list[tuple[str, list[str]]] = []
    seen: set[str] = set()
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override '{item}': expected key=value (e.g. optim.lr=1e-3,1e-4)")
        key, value = item.split("=", 1)
        if key in seen:
            raise ConfigError(f"override '{item}': key '{key}' given twice (list its values once: {key}=a,b)")
        seen.add(key)
        values = split_values(value, item)
        if len(values) == 1:
            fixed.append(item)
        elif key == "run.dir":
            raise ConfigError(f"override '{item}': run.dir cannot be swept (run i of a sweep writes to run.dir/<i>/)")
        else:
            axes.append((key, values))
    return Grid(fixed, axes)
