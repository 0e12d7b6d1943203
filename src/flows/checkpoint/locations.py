"""Where a run's files are now: the run layout's directory names and paths stored in a run config, relocated.

`flows fit` stores data.root and run.dir as absolute paths; a run directory moved (or copied to another
machine) with its data beside it still finds the data: a stored path that no longer exists is looked for at
the same place relative to the checkpoint's current run directory.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

CHECKPOINTS = "checkpoints"
EXPORT_DIR = "export"


def run_dir_of(ckpt_path: str | os.PathLike) -> Path | None:
    """The run directory a checkpoint file lies in now (RUN/checkpoints/*.ckpt, RUN/export/*.ckpt), else None."""
    path = Path(ckpt_path).resolve()
    return path.parent.parent if path.parent.name in (CHECKPOINTS, EXPORT_DIR) else None


def relocated(stored: str | os.PathLike, config: dict[str, Any], ckpt_path: str | os.PathLike | None) -> Path:
    """`stored` (a path from the run config) if it exists, else the same place relative to the run's current directory.

    Relative paths of older runs were relative to the launch directory, as run.dir was: their relation
    to run.dir still holds. Returns `stored` unchanged when neither exists (the caller names it)."""
    path = Path(stored)
    if path.exists() or ckpt_path is None:
        return path
    run_now = run_dir_of(ckpt_path)
    run_then = (config.get("run") or {}).get("dir")
    if run_now is None or not run_then:
        return path
    candidate = Path(os.path.normpath(run_now / os.path.relpath(path, run_then)))
    return candidate if candidate.exists() else path


def data_split_dir(config: dict[str, Any], split_key: str, ckpt_path: str | os.PathLike | None) -> Path:
    """data.root/<data.<split_key>_split> of a run config, relocated; FileNotFoundError when the config has no data.root."""
    data = config.get("data") or {}
    if "root" not in data:
        raise FileNotFoundError("the checkpoint's config has no data.root: pass --data SPLIT_DIR")
    return relocated(data["root"], config, ckpt_path) / str(data.get(f"{split_key}_split", split_key))
