"""Outputs get the mode the user's umask gives (issue 14 item 5), not mkstemp's 0600."""

from __future__ import annotations

import os
import stat

import pytest
from fit_utils import DEMO_CONFIG, make_data_root, tiny_overrides

from flows.cli import main
from flows.io.atomic import atomic_write, atomic_write_text, current_umask


@pytest.fixture
def umask():
    old = os.umask(0o022)
    os.umask(old)

    def set_mask(mask: int) -> None:
        os.umask(mask)

    yield set_mask
    os.umask(old)


def _mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


@pytest.mark.parametrize("mask", [0o022, 0o027, 0o002, 0o077])
def test_atomic_write_follows_umask(tmp_path, umask, mask):
    umask(mask)
    assert current_umask() == mask
    atomic_write_text(tmp_path / "a.txt", "x")
    with atomic_write(tmp_path / "b.bin") as f:
        f.write(b"y")
    plain = tmp_path / "plain.txt"
    plain.write_text("z")  # what open() gives a new file under this umask
    assert _mode(tmp_path / "a.txt") == _mode(tmp_path / "b.bin") == _mode(plain) == 0o666 & ~mask


def test_command_outputs_are_readable_by_the_group(tmp_path, umask):
    umask(0o022)
    data = make_data_root(tmp_path / "data", num_train=4, num_val=2)
    run = tmp_path / "run"
    assert main(["fit", "--config", str(DEMO_CONFIG), *tiny_overrides(data, run), "trainer.max_steps=2"]) == 0
    ckpt = run / "export" / "flows.ckpt"
    pred, report, ens = tmp_path / "p.npz", tmp_path / "m.json", tmp_path / "ens.ckpt"
    assert main(["predict", "--ckpt", str(ckpt), "--data", str(data / "val"), "--out", str(pred)]) == 0
    assert main(["validate", "--ckpt", str(ckpt), "--data", str(data / "val"), "--json", str(report)]) == 0
    assert main(["ensemble", "--out", str(ens), str(ckpt), str(run / "checkpoints" / "last.ckpt")]) == 0
    outputs = [ckpt, run / "checkpoints" / "last.ckpt", run / "config.yaml", pred, report, ens]
    assert {str(p): oct(_mode(p)) for p in outputs} == {str(p): oct(0o644) for p in outputs}
