"""Shared fixtures: the real WOMD sample lives in ../shared/womd_sample (never copied here)."""

from __future__ import annotations

import importlib.util
import os
from collections.abc import Callable
from pathlib import Path
from types import ModuleType

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]


def _find_shared() -> Path:
    env = os.environ.get("FLOWS_SHARED_DIR")
    if env:
        return Path(env)
    return REPO_ROOT.parent / "shared"


SHARED_DIR = _find_shared()
WOMD_SAMPLE_DIR = SHARED_DIR / "womd_sample"
WOMD_SAMPLE_FILE = WOMD_SAMPLE_DIR / "motion_data_one_scenario.tfrecord"
METRIC_CASES_DIR = WOMD_SAMPLE_DIR / "metric_cases"


@pytest.fixture(scope="session")
def womd_sample_file() -> Path:
    """Path of the real one-scenario WOMD TFRecord."""
    if not WOMD_SAMPLE_FILE.exists():
        pytest.fail(f"WOMD sample not found at {WOMD_SAMPLE_FILE}; set FLOWS_SHARED_DIR")
    return WOMD_SAMPLE_FILE


@pytest.fixture(scope="session")
def metric_cases_dir() -> Path:
    """Directory of official metric cases."""
    if not METRIC_CASES_DIR.exists():
        pytest.fail(f"metric cases not found at {METRIC_CASES_DIR}; set FLOWS_SHARED_DIR")
    return METRIC_CASES_DIR


@pytest.fixture(scope="session")
def bench_module() -> Callable[[str], ModuleType]:
    """A loader of bench/<name>.py by its path (bench/ is scripts, not a package): name -> the module."""

    def load(name: str) -> ModuleType:
        spec = importlib.util.spec_from_file_location(f"bench_{name}", REPO_ROOT / "bench" / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module

    return load
