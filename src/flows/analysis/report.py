"""Writing analysis results: Markdown tables, JSON and PNG figures, each atomically."""

from __future__ import annotations

import io
import json
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from flows.io.atomic import atomic_write


def fmt(value: Any, digits: int = 4) -> str:
    """A table cell: floats to `digits` decimals, None/NaN as '-'."""
    if value is None:
        return "-"
    if isinstance(value, float):
        if not math.isfinite(value):
            return "-"
        return f"{value:.{digits}f}"
    return str(value)


def markdown_table(headers: Sequence[str], rows: Sequence[Sequence[Any]], digits: int = 4) -> str:
    """A GitHub Markdown table."""
    def cell(text: str) -> str:
        return text.replace("|", "\\|")  # a literal bar (|Y - A|) would split the cell

    lines = ["| " + " | ".join(cell(h) for h in headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    for row in rows:
        if len(row) != len(headers):
            raise ValueError(f"markdown_table: row {list(row)} has {len(row)} cells, expected {len(headers)}")
        lines.append("| " + " | ".join(cell(fmt(c, digits)) for c in row) + " |")
    return "\n".join(lines)


def json_clean(obj: Any) -> Any:
    """Strict-JSON copy: non-finite floats -> None, tuples -> lists, numpy scalars -> Python."""
    if isinstance(obj, dict):
        return {str(k): json_clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_clean(v) for v in obj]
    if hasattr(obj, "item") and not isinstance(obj, (str, bytes)):
        try:
            obj = obj.item()
        except (ValueError, TypeError):
            return str(obj)
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def write_text(path: str | os.PathLike, text: str) -> Path:
    """Text written atomically."""
    with atomic_write(path) as f:
        f.write(text.encode())
    return Path(path)


def write_json(path: str | os.PathLike, obj: Any) -> Path:
    """Strict JSON (indent 2) written atomically."""
    return write_text(path, json.dumps(json_clean(obj), indent=2, allow_nan=False) + "\n")


def write_png(path: str | os.PathLike, figure: Any) -> Path:
    """A matplotlib figure saved as PNG atomically."""
    buf = io.BytesIO()
    figure.savefig(buf, format="png", dpi=120, bbox_inches="tight")
    with atomic_write(path) as f:
        f.write(buf.getvalue())
    return Path(path)


def write_result(out_dir: str | os.PathLike, result) -> dict[str, str]:
    """OUT/KIND.json, OUT/KIND.md and (when the result has a figure) OUT/KIND.png; returns the paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"json": str(write_json(out / f"{result.kind}.json", result.data)),
             "markdown": str(write_text(out / f"{result.kind}.md", result.markdown + "\n"))}
    if result.figure is not None:
        paths["png"] = str(write_png(out / f"{result.kind}.png", result.figure))
    return paths


def new_figure(ncols: int = 1, width: float = 5.0, height: float = 3.6):
    """(figure, axes): a pyplot-free Figure (no GUI backend, nothing to close)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width * ncols, height))
    axes = fig.subplots(1, ncols, squeeze=False)
    return fig, list(axes[0])
