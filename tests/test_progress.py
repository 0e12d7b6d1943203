"""Progress bars (issue 14 item 2): a total and an ETA when stdout is a terminal; none otherwise or with --no-progress."""

from __future__ import annotations

import argparse
import re
import sys

from flows.cli import main
from flows.cli._progress import loader_bar, progress_enabled


def terminal(monkeypatch) -> None:
    """The test's (captured) stdout reports a terminal; called in the test body, where capture has swapped the streams."""
    monkeypatch.setattr(sys.stdout, "isatty", lambda: True)


def test_enabled_only_on_a_terminal_without_no_progress(monkeypatch):
    monkeypatch.setattr(sys.stdout, "isatty", lambda: False)
    assert not progress_enabled(argparse.Namespace(no_progress=False))
    monkeypatch.setattr(sys.stdout, "isatty", lambda: True)
    assert progress_enabled(argparse.Namespace(no_progress=False))
    assert not progress_enabled(argparse.Namespace(no_progress=True))


def test_synth_and_prep_bars_have_totals(tmp_path, monkeypatch, capsys):
    terminal(monkeypatch)
    assert main(["synth", "--out", str(tmp_path / "tfr"), "--num-scenes", "3", "--shards", "2"]) == 0
    err = capsys.readouterr().err
    assert re.search(r"synth: 100%.*3/3 \[", err), err
    assert main(["prep", "--input", str(tmp_path / "tfr" / "*.tfrecord"), "--output", str(tmp_path / "val"),
                 "--split", "val"]) == 0
    err = capsys.readouterr().err
    assert re.search(r"prep val job 0/1: 100%.*3/3 \[", err), err  # the total: records counted before the parse
    assert main(["synth", "--out", str(tmp_path / "tfr2"), "--num-scenes", "2", "--no-progress"]) == 0
    assert "synth:" not in capsys.readouterr().err


class _Loader(list):
    def __init__(self, batches, scenes):
        super().__init__(batches)
        self.dataset = range(scenes)


def test_loader_bar_counts_scenes_and_shows_an_eta(monkeypatch, capsys):
    terminal(monkeypatch)
    batches = [{"scenario_id": ["a", "b"]}, {"scenario_id": ["c", "d"]}, {"scenario_id": ["e"]}]
    args = argparse.Namespace(no_progress=False)
    assert list(loader_bar(args, _Loader(batches, 5), "validate")) == batches
    err = capsys.readouterr().err
    assert re.search(r"validate: 100%.*5/5 \[\d\d:\d\d<\d\d:\d\d", err), err  # elapsed<remaining: the ETA
