"""A prepared split of synthetic scenes in one call: `flows synth` then `flows prep`, as library calls."""

from __future__ import annotations

import os
from pathlib import Path

from data_prep.prep import run_prep
from data_prep.synth.generate import write_synth


def write_synthetic_split(raw_dir: str | os.PathLike, split_dir: str | os.PathLike, num_scenes: int,
                          seed: int = 0, split: str = "val") -> Path:
    """Synthesise `num_scenes` scenes (TFRecords under raw_dir) and prepare them as `split` in split_dir."""
    raw_dir, split_dir = Path(raw_dir), Path(split_dir)
    write_synth(raw_dir, num_scenes, seed)
    run_prep(str(raw_dir / "*"), split_dir, split, progress=False)
    return split_dir
