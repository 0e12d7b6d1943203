"""How a run was launched: its config file and overrides, the flows source's git commit, package versions.

`flows fit` / `flows finetune` stamp this into the run's `provenance` section, so `config.yaml` and
every checkpoint say what produced them (never set by hand: a stamped value replaces it).
"""

from __future__ import annotations

import subprocess
from collections.abc import Sequence
from importlib import metadata
from pathlib import Path
from typing import Any

from omegaconf import DictConfig

PACKAGES = ("torch", "lightning", "torchmetrics", "numpy")
_SOURCE_DIR = Path(__file__).resolve().parent


def _git(*args: str) -> str | None:
    try:
        proc = subprocess.run(["git", "-C", str(_SOURCE_DIR), *args], capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None  # no git on this machine
    return proc.stdout.strip() if proc.returncode == 0 else None


def git_state(ignore: Sequence[str] = ()) -> tuple[str | None, bool | None]:
    """(commit, dirty) of the git checkout holding the flows source; (None, None) for an installed package.

    `ignore`: paths from the checkout's root whose changes do not count (e.g. a benchmark's results files).
    """
    commit = _git("rev-parse", "HEAD")
    if commit is None:
        return None, None
    # tracked files only: run outputs and scratch files beside the checkout say nothing about the code
    spec = ["--", ":(top)", *(f":(top,exclude){p}" for p in ignore)] if ignore else []
    status = _git("status", "--porcelain", "--untracked-files=no", *spec)
    return commit, None if status is None else bool(status)


def bench_code_state() -> dict[str, Any]:
    """{"commit", "clean"} of the code a benchmark runs (its own results files aside), for bench/results files."""
    commit, dirty = git_state(ignore=("bench/results",))
    return {"commit": commit or "unknown", "clean": dirty is False}


def package_versions(names: Sequence[str] = PACKAGES) -> dict[str, str]:
    """Installed version of each package ('not installed' when absent)."""
    out = {}
    for name in names:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def provenance(config_file: str | None, overrides: Sequence[str]) -> dict[str, Any]:
    """The `provenance` section of a run launched from `config_file` with `overrides`."""
    commit, dirty = git_state()
    return {"config_file": None if config_file is None else str(config_file), "overrides": [str(o) for o in overrides],
            "git_commit": commit, "git_dirty": dirty, "versions": package_versions()}


def stamp(cfg: DictConfig, config_file: str | None, overrides: Sequence[str]) -> DictConfig:
    """Replace `cfg.provenance` with this launch's (in place); returns `cfg`."""
    for key, value in provenance(config_file, overrides).items():
        cfg.provenance[key] = value  # key by key: the section stays typed by the schema
    return cfg
