"""Relocatable runs (issue 14 item 4): a run directory moved elsewhere, used from another directory, still validates."""

from __future__ import annotations

import shutil

import pytest
import yaml
from fit_utils import DEMO_CONFIG, make_data_root, tiny_overrides

from flows.checkpoint.locations import data_split_dir, relocated, run_dir_of
from flows.cli import main


@pytest.fixture(scope="module")
def project(tmp_path_factory):
    """A run and its data side by side in one project directory, trained with relative paths from inside it."""
    root = tmp_path_factory.mktemp("reloc") / "project"
    make_data_root(root / "data", num_train=4, num_val=2)
    mp = pytest.MonkeyPatch()
    mp.chdir(root)
    try:
        args = ["fit", "--config", str(DEMO_CONFIG), *tiny_overrides("data", "run"), "trainer.max_steps=2"]
        assert main(args) == 0
    finally:
        mp.undo()
    return root


def test_stored_paths_are_absolute(project):
    cfg = yaml.safe_load((project / "run" / "config.yaml").read_text())
    assert cfg["data"]["root"] == str(project / "data") and cfg["run"]["dir"] == str(project / "run")


def test_moved_run_with_its_data_validates_from_elsewhere(project, tmp_path, monkeypatch, capsys):
    moved = tmp_path / "elsewhere" / "project"
    shutil.copytree(project, moved)
    hidden = project.with_name("project-hidden")
    project.rename(hidden)  # the stored absolute paths now lead nowhere
    try:
        monkeypatch.chdir(tmp_path)
        capsys.readouterr()
        assert main(["validate", "--ckpt", str(moved / "run" / "export" / "flows.ckpt")]) == 0
        assert f"on {moved / 'data' / 'val'}" in capsys.readouterr().out
        assert main(["profile", "--ckpt", str(moved / "run" / "checkpoints" / "last.ckpt"), "--steps", "1",
                     "--batch-sizes", "1", "--latency-scenes", "1", "--repeats", "1", "--warmup", "0",
                     "--out", str(tmp_path / "prof")]) == 0
        assert "mAP" in (tmp_path / "prof" / "profile.md").read_text()
    finally:
        hidden.rename(project)


def test_moved_run_alone_keeps_its_data(project, tmp_path, monkeypatch, capsys):
    moved = tmp_path / "run-copy"
    shutil.copytree(project / "run", moved)
    monkeypatch.chdir(tmp_path)
    capsys.readouterr()
    assert main(["validate", "--ckpt", str(moved / "export" / "flows.ckpt")]) == 0
    assert f"on {project / 'data' / 'val'}" in capsys.readouterr().out


def test_relative_paths_of_older_runs_follow_the_run(tmp_path, monkeypatch):
    """A config written with launch-relative paths: data.root keeps its relation to run.dir."""
    monkeypatch.chdir(tmp_path)  # from a checkout holding a `make demo` output, runs/demo/data would be found as stored
    new = tmp_path / "moved"
    (new / "run" / "export").mkdir(parents=True)
    (new / "data" / "val").mkdir(parents=True)
    ckpt = new / "run" / "export" / "flows.ckpt"
    config = {"run": {"dir": "runs/demo/run"}, "data": {"root": "runs/demo/data", "val_split": "val"}}
    assert run_dir_of(ckpt) == new / "run"
    assert relocated("runs/demo/data", config, ckpt) == new / "data"
    assert data_split_dir(config, "val", ckpt) == new / "data" / "val"
    assert str(relocated("runs/demo/nothing", config, ckpt)) == "runs/demo/nothing"  # found nowhere: as stored
    assert run_dir_of(tmp_path / "loose.ckpt") is None
