"""Issue 13, evaluation: metrics never drop a row silently, no ground truth is an error, outputs never
replace inputs, submissions refuse what the server would. One tiny 2-step model shared by the module."""

from __future__ import annotations

import math

import pytest
import torch
from data_scene_factory import random_scene, write_split
from fit_utils import DEMO_CONFIG, make_data_root, tiny_overrides
from metrics_scenes import gt_paths, straight_gt

from flows.cli import main
from flows.metrics.checks import MetricsError
from flows.metrics.motion_metrics import MotionMetrics

NUM_VAL = 4
SUBMIT_META = ["--account-name", "a@example.org", "--method-name", "m", "--authors", "A", "--affiliation", "Lab",
               "--description", "d"]


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval")
    data = make_data_root(root / "data", num_train=4, num_val=NUM_VAL)
    run = root / "run"
    assert main(["fit", "--config", str(DEMO_CONFIG), *tiny_overrides(data, run), "trainer.max_steps=2",
                 "trainer.limit_val_batches=0", "callbacks.metrics=false"]) == 0
    return data, run / "export" / "flows.ckpt"


@pytest.mark.parametrize("what", ["trajectory", "score"])
def test_metrics_refuse_nan_rows_instead_of_dropping_them(what):
    gt = straight_gt([5.0, 8.0, 10.0, 12.0])
    traj = gt_paths(gt, 6) + 1.0
    score = torch.full((4, 6), 1 / 6, dtype=torch.float64)
    good = MotionMetrics()
    good.update(traj, score, gt)
    assert good.compute()["average"]["minADE"] == pytest.approx(math.sqrt(2.0), rel=1e-6)
    if what == "trajectory":
        traj[1, 2, 7, 0] = float("nan")  # one point of one mode: the old code scored this agent better
    else:
        score[3, 0] = float("nan")
    with pytest.raises(MetricsError, match=rf"1 of 4 predicted agents have NaN or infinite {what} .*scenario hand_made object {1 if what == 'trajectory' else 3}"):
        MotionMetrics().update(traj, score, gt)


def test_metrics_refuse_nan_ground_truth():
    gt = straight_gt([5.0, 8.0])
    gt.states[0, 30, 2] = float("nan")
    with pytest.raises(MetricsError, match="NaN or infinite ground truth .*object 0"):
        MotionMetrics().update(gt_paths(gt, 6), torch.full((2, 6), 1 / 6), gt)


def test_validate_with_nan_predictions_fails(model, tmp_path, capsys):
    data, ckpt = model
    raw = torch.load(ckpt, map_location="cpu", weights_only=False)
    for k, v in raw["model_state_dict"].items():
        if v.is_floating_point() and "scoring" in k:
            v.fill_(float("nan"))
    bad = tmp_path / "nan.ckpt"
    torch.save(raw, bad)
    for command in ("validate", "test"):
        assert main([command, "--ckpt", str(bad), "--data", str(data / "val"), "--json", str(tmp_path / "m.json")]) == 2
        err = capsys.readouterr().err
        assert f"{NUM_VAL * 2} of {NUM_VAL * 2} predicted agents have NaN" in err and "va0" in err
    assert not (tmp_path / "m.json").exists()


def test_validate_without_ground_truth_fails(model, tmp_path, capsys):
    data, ckpt = model
    scenes = [random_scene(num_agents=10, num_targets=2, num_map=12, seed=i, scenario_id=f"t{i}") for i in range(2)]
    for s in scenes:
        s["future_valid"][:] = False
        s["future"][:] = 0.0
    write_split(tmp_path / "nogt", scenes, "val")
    write_split(tmp_path / "test", scenes, "test")
    assert main(["validate", "--ckpt", str(ckpt), "--data", str(tmp_path / "nogt")]) == 2
    assert "no target has a valid ground-truth future" in capsys.readouterr().err
    assert main(["test", "--ckpt", str(ckpt), "--data", str(tmp_path / "test")]) == 2
    assert "a test split" in capsys.readouterr().err


def test_ensemble_out_never_replaces_a_member(model, tmp_path, capsys):
    _, ckpt = model
    member = tmp_path / "m.ckpt"
    member.write_bytes(ckpt.read_bytes())
    before = member.read_bytes()
    assert main(["ensemble", "--out", str(tmp_path / "." / "m.ckpt"), str(member), str(ckpt)]) == 2
    assert "is one of the members" in capsys.readouterr().err
    assert member.read_bytes() == before


def test_submit_refuses_what_the_server_would(model, tmp_path, capsys):
    data, ckpt = model
    base = ["submit", "--ckpt", str(ckpt), "--data", str(data / "val")]
    assert main([*base, "--out", str(tmp_path), *SUBMIT_META]) == 2
    assert "is a directory" in capsys.readouterr().err
    assert main([*base, "--out", str(tmp_path / "s.tar.gz"), "--account-name", " ", "--method-name", "m"]) == 2
    assert "--account-name is empty" in capsys.readouterr().err
    assert main([*base, "--out", str(tmp_path / "s.tar.gz"), "--account-name", "a", "--method-name", ""]) == 2
    assert "--method-name is empty" in capsys.readouterr().err
    assert main([*base, "--out", str(tmp_path / "s.tar.gz"), *SUBMIT_META, "--shards", "100"]) == 1
    assert f"--shards 100 but only {NUM_VAL} scenarios" in capsys.readouterr().err
    assert not (tmp_path / "s.tar.gz").exists()
    assert main([*base, "--out", str(tmp_path / "s.tar.gz"), *SUBMIT_META, "--shards", str(NUM_VAL)]) == 0


def test_predict_out_that_is_a_directory_is_one_line(model, tmp_path, capsys):
    data, ckpt = model
    rc = main(["predict", "--ckpt", str(ckpt), "--data", str(data / "val"), "--out", str(tmp_path)])
    err = capsys.readouterr().err.strip()
    assert rc != 0 and "Traceback" not in err and len(err.splitlines()) == 1 and str(tmp_path) in err, err
