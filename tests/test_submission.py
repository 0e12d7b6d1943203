"""Submissions: tar.gz round trip, 2 Hz / 6-mode form, metadata, refusal of incomplete predictions."""

from __future__ import annotations

import numpy as np
import pytest

from flows.cli import main
from flows.io.predictions import PredictionsError
from flows.io.submission import (
    SubmissionMetadata,
    build_submissions,
    read_submission,
    submission_to_predictions,
)

REQUIRED = {"s0": [5, 7], "s1": [1], "s2": [4, 2, 9]}


def _pred(num_modes=8, steps=80, seed=0):
    rng = np.random.default_rng(seed)
    keys = [(s, o) for s, ids in REQUIRED.items() for o in ids][::-1]  # any row order
    return {
        "scenario_id": np.array([k[0] for k in keys]),
        "object_id": np.array([k[1] for k in keys], dtype=np.int64),
        "trajectory": rng.normal(size=(len(keys), num_modes, steps, 2)).astype(np.float32) * 100,
        "score": rng.random((len(keys), num_modes)).astype(np.float32),
    }


def test_round_trip_through_tar_gz(tmp_path):
    from flows.io.submission import write_submission

    pred = _pred()
    meta = SubmissionMetadata("me@x.org", "flows", authors=["A", "B"], num_model_parameters="1M", uses_lidar_data=False)
    path = tmp_path / "sub.tar.gz"
    write_submission(path, build_submissions(pred, REQUIRED, meta, num_shards=2))
    shards = read_submission(path)
    assert len(shards) == 2
    assert shards[0].account_name == "me@x.org" and list(shards[1].authors) == ["A", "B"]
    assert shards[0].submission_type == shards[0].MOTION_PREDICTION
    back = submission_to_predictions(shards)
    assert back["trajectory"].shape == (6, 6, 16, 2)  # at most 6 modes, 16 points at 2 Hz
    assert sorted(set(back["scenario_id"].tolist())) == sorted(REQUIRED)
    for r, (s, o) in enumerate(zip(back["scenario_id"], back["object_id"], strict=True)):
        src = [i for i in range(len(pred["object_id"])) if pred["scenario_id"][i] == s and pred["object_id"][i] == o]
        assert len(src) == 1
        np.testing.assert_array_equal(back["trajectory"][r], pred["trajectory"][src[0], :6, 4::5])
        np.testing.assert_array_equal(back["score"][r], pred["score"][src[0], :6])
    # The object order inside each scenario follows tracks_to_predict.
    assert [int(o) for s, o in zip(back["scenario_id"], back["object_id"], strict=True) if s == "s2"] == [4, 2, 9]


def test_missing_agent_refused_with_scenario_and_object(tmp_path):
    pred = _pred()
    keep = ~((pred["scenario_id"] == "s2") & (pred["object_id"] == 2))
    pred = {k: v[keep] for k, v in pred.items()}
    with pytest.raises(PredictionsError) as info:
        build_submissions(pred, REQUIRED, SubmissionMetadata("a", "m"))
    assert "scenario s2 object 2" in str(info.value)


def test_missing_scenario_and_extra_agent_named():
    pred = _pred()
    keep = pred["scenario_id"] != "s1"
    pred = {k: v[keep] for k, v in pred.items()}
    pred["object_id"][0] = 77
    with pytest.raises(PredictionsError) as info:
        build_submissions(pred, REQUIRED, SubmissionMetadata("a", "m"))
    msg = str(info.value)
    assert "scenario s1 object 1" in msg and "scenarios without any prediction: s1" in msg and "object 77" in msg


def test_cli_from_official_case_and_refusal(tmp_path, womd_sample_file, metric_cases_dir, capsys):
    out = tmp_path / "sub.tar.gz"
    npz = metric_cases_dir / "gt_noisy.npz"
    rc = main(["submit", "--out", str(out), "--predictions", str(npz), "--scenarios", str(womd_sample_file),
               "--account-name", "a@b.c", "--method-name", "FlowS", "--authors", "X", "Y", "--shards", "1",
               "--affiliation", "Lab", "--description", "one-step flows",
               "--uses-lidar-data", "false", "--num-model-parameters", "3.1M"])
    assert rc == 0
    back = submission_to_predictions(read_submission(out))
    with np.load(npz) as d:
        for r, oid in enumerate(back["object_id"]):
            src = int(np.nonzero(d["object_id"] == oid)[0][0])
            np.testing.assert_array_equal(back["trajectory"][r], d["trajectory"][src][:, 4::5])
    # Drop one agent: refused, nothing written.
    with np.load(npz) as d:
        pred = {k: d[k][1:] for k in d.files}
        missing = int(d["object_id"][0])
    bad = tmp_path / "bad.npz"
    np.savez(bad, **pred)
    out2 = tmp_path / "never.tar.gz"
    rc = main(["submit", "--out", str(out2), "--predictions", str(bad), "--scenarios", str(womd_sample_file),
               "--account-name", "a", "--method-name", "m", "--authors", "X", "--affiliation", "Lab",
               "--description", "d", "--num-model-parameters", "1"])
    assert rc == 1 and not out2.exists()
    assert f"scenario 637f20cafde22ff8 object {missing}" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.npz", "sub.tar.gz"]
