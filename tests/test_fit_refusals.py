"""Issue 13, fit: runs are never silently overwritten or mixed, a NaN loss stops the run, signals give
a non-zero status after saving, bad configs and checkpoints are one line. Tiny model, 2-step fits."""

from __future__ import annotations

import errno
import signal

import numpy as np
import pytest
import torch
from data_scene_factory import random_scene, write_split
from fit_utils import DEMO_CONFIG, make_data_root, signal_after_first_checkpoint, tiny_overrides

from flows.cli import main
from flows.config import load_config
from flows.train import AtomicCheckpointIO, build_loggers, run_dir_lock

FAST = ["trainer.limit_val_batches=0", "callbacks.metrics=false", "trainer.max_epochs=50"]


def _fit(data_root, run_dir, *extra, flags=()):
    return main(["fit", *flags, "--config", str(DEMO_CONFIG), *tiny_overrides(data_root, run_dir), *FAST, *extra])


def _snapshot(run_dir):
    return {p.relative_to(run_dir): p.read_bytes() for p in sorted(run_dir.rglob("*"))
            if p.is_file() and p.suffix in (".ckpt", ".yaml", ".txt")}


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    return make_data_root(tmp_path_factory.mktemp("data"), num_train=4, num_val=2)


@pytest.fixture(scope="module")
def trained(data_root, tmp_path_factory):
    """One finished 2-step run (reused read-only by the tests below)."""
    run = tmp_path_factory.mktemp("runs") / "a"
    assert _fit(data_root, run, "trainer.max_steps=2") == 0
    return run


def test_existing_run_dir_is_refused_without_resume_or_overwrite(data_root, trained, tmp_path, capsys):
    import shutil

    run = tmp_path / "copy"
    shutil.copytree(trained, run)
    before = _snapshot(run)
    assert _fit(data_root, run, "trainer.max_steps=1", "seed=5") == 2
    err = capsys.readouterr().err
    assert f"run.dir={run} already holds a run" in err and "--overwrite" in err and "--resume last" in err
    assert _snapshot(run) == before  # nothing replaced
    assert _fit(data_root, run, "trainer.max_steps=1", "seed=5", flags=["--overwrite"]) == 0
    ckpt = torch.load(run / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    assert ckpt["global_step"] == 1 and ckpt["flows"]["config"]["seed"] == 5


def test_resume_last_with_explicit_new_run_dir_never_takes_a_sibling(data_root, trained, capsys):
    sibling = _snapshot(trained)
    new = trained.parent / "new"
    assert _fit(data_root, new, "trainer.max_steps=4", "--resume", "last") == 2
    assert f"no {new / 'checkpoints' / 'last.ckpt'}" in capsys.readouterr().err
    assert _snapshot(trained) == sibling and not (new / "config.yaml").exists()


def test_second_fit_into_the_same_run_dir_is_refused(data_root, tmp_path, capsys):
    run = tmp_path / "busy"
    with run_dir_lock(run):  # as if another fit held it
        assert _fit(data_root, run, "trainer.max_steps=1") == 2
    assert "another `flows fit` is writing this run" in capsys.readouterr().err
    assert not (run / "config.yaml").exists()


def test_empty_train_split_is_refused(tmp_path, capsys):
    root = tmp_path / "data"
    write_split(root / "train", [], "train")
    write_split(root / "val", [random_scene(num_agents=10, num_targets=2, num_map=12, seed=1)], "val")
    assert _fit(root, tmp_path / "run", "trainer.max_steps=2") == 2
    assert "holds 0 scenes" in capsys.readouterr().err
    assert not (tmp_path / "run" / "checkpoints" / "last.ckpt").exists()


def test_non_finite_loss_stops_at_once_and_keeps_finite_weights(tmp_path, capsys):
    root = tmp_path / "data"
    scenes = []
    for i in range(4):
        scene = random_scene(num_agents=10, num_targets=2, num_map=12, seed=i, scenario_id=f"n{i}")
        scene["history"][scene["target_index"], :, 6] = np.nan  # hand-built shards bypass prep's check
        scenes.append(scene)
    write_split(root / "train", scenes, "train")
    write_split(root / "val", scenes[:2], "val")
    run = tmp_path / "run"
    assert _fit(root, run, "trainer.max_steps=5") == 2
    err = capsys.readouterr().err
    assert "training loss is nan at step 0" in err and str(run / "checkpoints" / "last.ckpt") in err
    ckpt = torch.load(run / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    assert all(torch.isfinite(v).all() for v in ckpt["state_dict"].values() if v.is_floating_point())


def test_resume_from_a_checkpoint_of_another_size_or_truncated_is_one_line(data_root, trained, tmp_path, capsys):
    last = trained / "checkpoints" / "last.ckpt"
    assert _fit(data_root, tmp_path / "r1", "trainer.max_steps=3", "model.encoder.d_model=8", "--resume", str(last)) == 2
    err = capsys.readouterr().err.strip()
    assert "shape differences, e.g." in err and len(err.splitlines()) == 1, err
    cut = tmp_path / "cut.ckpt"
    cut.write_bytes(last.read_bytes()[: last.stat().st_size // 2])
    assert _fit(data_root, tmp_path / "r2", "trainer.max_steps=3", "--resume", str(cut)) == 2
    err = capsys.readouterr().err.strip()
    assert "truncated or damaged" in err and len(err.splitlines()) == 1, err


def test_a_flipped_byte_is_refused_everywhere(data_root, trained, tmp_path, capsys):
    from flows.io.checksum import ChecksumError, verify_checksum

    for name in ("checkpoints/last.ckpt", "export/flows.ckpt"):
        good = trained / name
        assert verify_checksum(good) is True  # every checkpoint flows writes carries the trailer
        raw = bytearray(good.read_bytes())
        raw[len(raw) // 2] ^= 0x01
        bad = tmp_path / good.name
        bad.write_bytes(bytes(raw))
        with pytest.raises(ChecksumError, match="checksum mismatch"):
            verify_checksum(bad)
    assert _fit(data_root, tmp_path / "r", "trainer.max_steps=3", "--resume", str(tmp_path / "last.ckpt")) == 2
    assert "checksum mismatch" in capsys.readouterr().err
    assert main(["validate", "--ckpt", str(tmp_path / "flows.ckpt"), "--data", str(data_root / "val")]) == 2
    err = capsys.readouterr().err.strip()
    assert "checksum mismatch" in err and len(err.splitlines()) == 1
    legacy = tmp_path / "legacy.ckpt"
    torch.save({"a": 1}, legacy)  # written by another tool: no trailer, accepted
    assert verify_checksum(legacy) is False


def test_bad_shard_is_one_line_not_a_traceback(data_root, tmp_path, capsys):
    import shutil

    root = tmp_path / "data"
    shutil.copytree(data_root, root)
    (root / "train" / "manifest.json").write_text("{not json")
    assert _fit(root, tmp_path / "run", "trainer.max_steps=1") == 2
    err = capsys.readouterr().err.strip()
    assert "manifest is not valid JSON" in err and "Traceback" not in err and len(err.splitlines()) == 1


@pytest.mark.parametrize(("override", "message"), [
    ("data.batch_size=0", "data.batch_size=0: expected an integer >= 1"),
    ("model.prior.num_modes=2", "fewer than the model.nms.num_out=6 trajectories"),
])
def test_config_values_that_cannot_work_name_the_key(data_root, tmp_path, capsys, override, message):
    assert _fit(data_root, tmp_path / "run", override) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_wandb_id_exists_before_the_run_and_resume_reuses_it(data_root, tmp_path, monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "offline")
    cfg = load_config(DEMO_CONFIG, [*tiny_overrides(data_root, tmp_path / "run"), "logger=wandb"])
    run = tmp_path / "run"
    run.mkdir()
    (first,) = [lg for lg in build_loggers(cfg, run) if type(lg).__name__ == "WandbLogger"]
    run_id = (run / "wandb_id.txt").read_text().strip()
    assert run_id and first._id == run_id  # the old code wrote 0 bytes: resume then crashed
    (again,) = [lg for lg in build_loggers(cfg, run, resume_wandb=True) if type(lg).__name__ == "WandbLogger"]
    assert again._id == run_id and again._wandb_init.get("resume") == "allow"


def test_full_disk_during_a_checkpoint_save_keeps_the_old_file(tmp_path, monkeypatch):
    path = tmp_path / "checkpoints" / "last.ckpt"
    AtomicCheckpointIO().save_checkpoint({"step": 1}, path)

    def full(obj, handle):
        handle.write(b"PK\x03\x04 partial")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(torch, "save", full)
    with pytest.raises(OSError, match="No space left"):
        AtomicCheckpointIO().save_checkpoint({"step": 2}, path)
    monkeypatch.undo()
    assert torch.load(path, weights_only=False) == {"step": 1}
    assert [p.name for p in path.parent.iterdir()] == ["last.ckpt"]


def test_sigint_saves_last_and_exits_non_zero(data_root, tmp_path):
    run = tmp_path / "run"
    args = ["--config", str(DEMO_CONFIG), *tiny_overrides(data_root, run), *FAST,
            "trainer.max_steps=100000", "callbacks.checkpoint.every_n_train_steps=1"]
    status, out, last = signal_after_first_checkpoint(args, run, signal.SIGINT)
    assert status == 128 + signal.SIGINT, out[-3000:]
    assert "interrupted at step" in out
    stopped = torch.load(last, map_location="cpu", weights_only=False)["global_step"]
    assert 1 <= stopped < 100000
