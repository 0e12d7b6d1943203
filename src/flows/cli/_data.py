"""The one data argument: a prepared split directory or TFRecord files / quoted globs, for every command that reads scenes.

Commands that run a checkpoint need a prepared split: given TFRecords they prepare them first
(`flows prep`, into a temporary directory removed afterwards). Commands that read scenarios
(metrics, plot, submit) read either form directly; a prepared split holds the ground truth and
the tracks_to_predict they need.
"""

from __future__ import annotations

import argparse
import contextlib
import glob
import os
import sys
import tempfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

DATA_HELP = ("prepared split directory (with manifest.json) or Scenario TFRecord files / quoted globs "
             "(prepared on the fly into a temporary directory)")


@dataclass(frozen=True)
class ScenarioSource:
    """Where the scenes come from: exactly one of `split_dir` (prepared) and `files` (TFRecords) is set."""

    flag: str
    given: tuple[str, ...]
    split_dir: Path | None = None
    files: tuple[str, ...] = ()

    def describe(self) -> str:
        """`flag value ...` as the user gave it (for messages)."""
        return f"{self.flag} {' '.join(self.given)}"


def expand(patterns: Sequence[str], flag: str = "--scenarios") -> list[str]:
    """Files of the given paths or globs, sorted within each pattern; ValueError naming a pattern that matches nothing."""
    files: list[str] = []
    for pattern in patterns:
        found = sorted(glob.glob(pattern)) if glob.has_magic(pattern) else [pattern]
        if not found:
            raise ValueError(f"{flag} {pattern!r} matches no file")
        files += [f for f in found if f not in files]
    return files


def is_prepared_split(path: str | os.PathLike) -> bool:
    """Whether `path` is a directory `flows prep` wrote (it holds manifest.json)."""
    return (Path(path) / "manifest.json").is_file()


def scenario_source(values: str | Sequence[str], flag: str) -> ScenarioSource:
    """Classify the data argument; FileNotFoundError / ValueError naming it when it is neither form."""
    given = (values,) if isinstance(values, str | os.PathLike) else tuple(values)
    given = tuple(os.fspath(v) for v in given)
    if not given:
        raise ValueError(f"{flag}: expected a prepared split directory or TFRecord files")
    if len(given) == 1 and os.path.isdir(given[0]):
        directory = Path(given[0])
        if is_prepared_split(directory):
            return ScenarioSource(flag, given, split_dir=directory)
        inside = sorted(str(p) for p in directory.iterdir() if p.is_file() and ".tfrecord" in p.name)
        if not inside:
            raise FileNotFoundError(f"{flag} {directory}: a directory that is neither a prepared split "
                                    "(no manifest.json; run `flows prep`) nor holds *.tfrecord* files")
        return ScenarioSource(flag, given, files=tuple(inside))
    prepared = [v for v in given if os.path.isdir(v)]
    if prepared:
        raise ValueError(f"{flag}: give one prepared split directory or TFRecord files, not a mix ({prepared[0]} is a directory)")
    files = expand(given, flag)
    missing = [f for f in files if not os.path.isfile(f)]
    if missing:
        raise FileNotFoundError(f"{flag} {missing[0]}: no such file")
    return ScenarioSource(flag, given, files=tuple(files))


def _split_for(files: Sequence[str], wanted: str) -> str:
    """The prep split for TFRecords: `wanted` ('val'/'test'); 'val' files without futures (WOMD test files) prep as 'test'."""
    if wanted == "test":
        return "test"
    from data_prep.scenarios import iter_scenarios

    for _, scenario in iter_scenarios(files[0]):
        if scenario.tracks and len(scenario.tracks[0].states) <= scenario.current_time_index + 1:
            return "test"
        break
    return wanted


@contextlib.contextmanager
def prepared_split(source: ScenarioSource, wanted: str = "val", progress: bool = False) -> Iterator[Path]:
    """A prepared split of the source: the directory itself, or its TFRecords prepared into a temporary one."""
    if source.split_dir is not None:
        yield source.split_dir
        return
    from data_prep.prep import run_prep

    split = _split_for(source.files, wanted)
    print(f"{source.flag}: preparing {len(source.files)} TFRecord file(s) as a {split} split in a temporary directory "
          f"(`flows prep --input ... --output DIR --split {split}` keeps one to reuse)", file=sys.stderr)
    with tempfile.TemporaryDirectory(prefix="flows-prep-") as tmp:
        out = Path(tmp) / split
        run_prep(list(source.files), out, split, progress=progress)
        yield out


def add_data_arg(p: argparse.ArgumentParser, *flags: str, required: bool = False, help_suffix: str = "") -> None:
    """The data argument under `flags` (the first names the attribute): one or more paths or quoted globs."""
    p.add_argument(*flags, nargs="+", required=required, default=None, metavar="PATH",
                   help=DATA_HELP + help_suffix)


def count_scenes(source: ScenarioSource) -> int:
    """Scenes of the source (the manifest's count, or the TFRecords' records): a progress bar's total."""
    if source.split_dir is not None:
        from data_prep.shards import read_manifest

        return int(read_manifest(source.split_dir).get("num_scenes", 0))
    from data_prep.tfrecord import count_records

    return sum(count_records(f) for f in source.files)


def tracks_to_predict(source: ScenarioSource, on_scene=None) -> dict[str, list[int]]:
    """scenario_id -> object ids of its tracks_to_predict (a split's targets), in the source's order."""
    if source.split_dir is not None:
        from data_prep.shards import open_split

        split = open_split(source.split_dir)
        required = {}
        for i in range(len(split)):
            rec = split[i]
            required[str(rec["scenario_id"])] = [int(x) for x in rec["track_ids"][rec["target_index"]]]
            if on_scene is not None:
                on_scene()
        return required
    from flows.io.submission import required_from_scenarios
    from flows.metrics.evaluate import iter_scenario_protos

    def scenes():
        for scenario in iter_scenario_protos(source.files):
            yield scenario
            if on_scene is not None:
                on_scene()

    return required_from_scenarios(scenes())
