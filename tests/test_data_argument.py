"""One data argument (issue 14 item 3): every command that reads scenes takes a prepared split or the TFRecords it
was prepared from, with the same results either way."""

from __future__ import annotations

import json
import os
import re
import stat
import sys

import numpy as np
import pytest
from fit_utils import DEMO_CONFIG, make_data_root, tiny_overrides

from flows.cli import main
from flows.io.submission import read_submission, submission_to_predictions

NUM_SCENES = 4


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("data_arg")
    tfr = root / "tfr"
    assert main(["synth", "--out", str(tfr), "--num-scenes", str(NUM_SCENES), "--seed", "3", "--shards", "2"]) == 0
    glob = str(tfr / "*.tfrecord")
    split = root / "prepared" / "val"
    assert main(["prep", "--input", glob, "--output", str(split), "--split", "val", "--no-progress"]) == 0
    data = make_data_root(root / "train_data", num_train=4, num_val=2)
    run = root / "run"
    assert main(["fit", "--config", str(DEMO_CONFIG), *tiny_overrides(data, run), "trainer.max_steps=2"]) == 0
    return {"glob": glob, "files": sorted(str(p) for p in tfr.glob("*.tfrecord")), "split": str(split),
            "ckpt": str(run / "export" / "flows.ckpt"), "tmp": root}


def _npz(path) -> dict:
    with np.load(path) as f:
        return {k: f[k] for k in f.files}


def test_validate_split_and_tfrecords_identical(setup, tmp_path):
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    assert main(["validate", "--ckpt", setup["ckpt"], "--data", setup["split"], "--json", str(a)]) == 0
    assert main(["validate", "--ckpt", setup["ckpt"], "--data", setup["glob"], "--json", str(b)]) == 0
    assert json.loads(a.read_text()) == json.loads(b.read_text())


def test_predict_split_and_tfrecords_identical(setup, tmp_path):
    a, b = tmp_path / "a.npz", tmp_path / "b.npz"
    assert main(["predict", "--ckpt", setup["ckpt"], "--data", setup["split"], "--out", str(a)]) == 0
    assert main(["predict", "--ckpt", setup["ckpt"], "--scenarios", *setup["files"], "--out", str(b)]) == 0
    pa, pb = _npz(a), _npz(b)
    assert pa.keys() == pb.keys()
    for k in pa:
        np.testing.assert_array_equal(pa[k], pb[k])
    assert len(set(pa["scenario_id"].tolist())) == NUM_SCENES


def test_metrics_split_and_tfrecords_agree(setup, tmp_path):
    pred = tmp_path / "p.npz"
    assert main(["predict", "--ckpt", setup["ckpt"], "--data", setup["split"], "--out", str(pred)]) == 0
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    assert main(["metrics", "--scenarios", setup["split"], "--predictions", str(pred), "--json", str(a)]) == 0
    assert main(["metrics", "--scenarios", setup["glob"], "--predictions", str(pred), "--json", str(b)]) == 0
    ra, rb = json.loads(a.read_text()), json.loads(b.read_text())
    # the shards keep x, y as integer micrometres in each scene's frame: the two ground truths differ by < 1e-6 m,
    # so the figures agree to that, not bit for bit
    for key, value in ra["average"].items():
        assert rb["average"][key] == pytest.approx(value, rel=1e-6, abs=1e-6), key
    assert ra["breakdowns"].keys() == rb["breakdowns"].keys()


def test_metrics_validate_agree(setup, tmp_path):
    """`flows metrics` of `flows predict` on the TFRecords = `flows validate` (the same targets and definitions)."""
    pred, m, v = tmp_path / "p.npz", tmp_path / "m.json", tmp_path / "v.json"
    assert main(["predict", "--ckpt", setup["ckpt"], "--data", setup["glob"], "--out", str(pred)]) == 0
    assert main(["metrics", "--scenarios", setup["glob"], "--predictions", str(pred), "--json", str(m)]) == 0
    assert main(["validate", "--ckpt", setup["ckpt"], "--data", setup["split"], "--json", str(v)]) == 0
    rm, rv = json.loads(m.read_text())["average"], json.loads(v.read_text())["average"]
    for key in ("minADE", "minFDE", "MissRate", "mAP"):
        assert rm[key] == pytest.approx(rv[key], rel=1e-4, abs=1e-5), key


def test_submit_split_and_tfrecords_same_targets(setup, tmp_path):
    pred = tmp_path / "p.npz"
    assert main(["predict", "--ckpt", setup["ckpt"], "--data", setup["split"], "--out", str(pred)]) == 0
    meta = ["--account-name", "a@b.c", "--method-name", "m", "--authors", "A", "--affiliation", "Lab",
            "--description", "d", "--num-model-parameters", "1"]
    subs = []
    for data in (setup["split"], setup["glob"]):
        out = tmp_path / f"s{len(subs)}.tar.gz"
        assert main(["submit", "--predictions", str(pred), "--data", data, "--out", str(out), *meta]) == 0
        subs.append(submission_to_predictions(read_submission(out)))
    for k in subs[0]:
        np.testing.assert_array_equal(subs[0][k], subs[1][k])


def test_plot_from_split_and_tfrecords(setup, tmp_path):
    pred = tmp_path / "p.npz"
    assert main(["predict", "--ckpt", setup["ckpt"], "--data", setup["split"], "--out", str(pred)]) == 0
    sid = str(_npz(pred)["scenario_id"][0])
    for i, data in enumerate((setup["split"], setup["glob"])):
        out = tmp_path / f"f{i}.png"
        assert main(["plot", "--scenarios", data, "--predictions", str(pred), "--scenario-id", sid, "--out", str(out)]) == 0
        assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_analyze_split_and_tfrecords_identical(setup, tmp_path):
    outs = []
    for i, data in enumerate((setup["split"], setup["glob"])):
        out = tmp_path / f"a{i}"
        assert main(["analyze", "smoothness", "--ckpt", setup["ckpt"], "--data", data, "--out", str(out)]) == 0
        outs.append(json.loads((out / "smoothness.json").read_text()))
    for d in outs:
        d["inputs"].pop("data")  # names the argument as given
    assert outs[0] == outs[1]


def test_bad_data_argument_is_named(setup, tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["validate", "--ckpt", setup["ckpt"], "--data", str(empty)]) == 2
    err = capsys.readouterr().err
    assert str(empty) in err and "neither a prepared split" in err
    assert main(["metrics", "--scenarios", str(tmp_path / "none-*.tfrecord"), "--predictions", str(empty)]) == 1
    assert "matches no file" in capsys.readouterr().err


def _modes(directory) -> set[int]:
    return {stat.S_IMODE(p.stat().st_mode) for p in directory.rglob("*") if p.is_file()}


@pytest.fixture
def umask_027():
    old = os.umask(0o027)
    yield 0o640
    os.umask(old)


def test_plot_gallery_split_and_tfrecords_agree(setup, tmp_path, monkeypatch, capsys, umask_027):
    """The gallery (issue 15) from the prepared split and from its TFRecords: the same scenes and errors; a bar over
    the scan and over the drawing; files with the umask's mode."""
    pred = tmp_path / "p.npz"
    assert main(["predict", "--ckpt", setup["ckpt"], "--data", setup["split"], "--out", str(pred)]) == 0
    monkeypatch.setattr(sys.stdout, "isatty", lambda: True)
    listings = []
    for i, data in enumerate((setup["split"], setup["glob"])):
        out = tmp_path / f"g{i}"
        assert main(["plot", "--scenarios", data, "--predictions", str(pred), "--all", "--out-dir", str(out)]) == 0
        err = capsys.readouterr().err
        assert re.search(rf"plot: reading scenes: 100%.*{NUM_SCENES}/{NUM_SCENES} \[", err), err
        assert re.search(rf"plot: drawing: 100%.*{NUM_SCENES}/{NUM_SCENES} \[", err), err
        assert _modes(out) == {umask_027}
        listings.append(json.loads((out / "gallery.json").read_text())["all"])
    split, tfr = listings
    assert sorted(e["scenario_id"] for e in split) == sorted(e["scenario_id"] for e in tfr)
    by_id = {e["scenario_id"]: e for e in tfr}
    for e in split:
        other = by_id[e["scenario_id"]]
        assert e["targets"] == other["targets"] and e["file"] == other["file"]
        # the same ground truth to the shards' micrometre (the predictions are float32 global coordinates)
        assert e["minADE"] == pytest.approx(other["minADE"], abs=1e-4)
        assert e["minFDE"] == pytest.approx(other["minFDE"], abs=1e-4)


def test_report_split_and_tfrecords_identical(setup, tmp_path, monkeypatch, capsys, umask_027):
    """`flows report` (issue 15) on the split and on its TFRecords (prepared on the fly): the same numbers and gallery;
    a bar per pass over the scenes; files with the umask's mode."""
    monkeypatch.setattr(sys.stdout, "isatty", lambda: True)
    reports = []
    for i, data in enumerate((setup["split"], setup["glob"])):
        out = tmp_path / f"r{i}"
        assert main(["report", "--ckpt", setup["ckpt"], "--data", data, "--out", str(out), "--steps", "1",
                     "--worst-k", "1", "--random-k", "1", "--timing-repeats", "1"]) == 0
        err = capsys.readouterr().err
        assert re.search(rf"report: 100%.*{NUM_SCENES}/{NUM_SCENES} \[", err), err
        assert re.search(rf"report \(pass 2\): 100%.*{NUM_SCENES}/{NUM_SCENES} \[", err), err  # the step sweep
        assert re.search(r"report: drawing the gallery: 100%.*2/2 \[", err), err
        assert _modes(out) == {umask_027}
        reports.append(json.loads((out / "report.json").read_text()))
    a, b = reports
    assert a["metrics"] == b["metrics"] and a["classes"] == b["classes"] and a["gallery"] == b["gallery"]
    assert [r["mAP"] for r in a["steps"]] == [r["mAP"] for r in b["steps"]]
