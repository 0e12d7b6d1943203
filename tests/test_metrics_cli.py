"""`flows metrics` and the predictions npz: official numbers end to end, and every kind of bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest

from flows.cli import main
from flows.io.predictions import PredictionsError, read_predictions, write_predictions


def _load(metric_cases_dir, name="gt_noisy"):
    with np.load(metric_cases_dir / f"{name}.npz") as d:
        return {k: d[k] for k in d.files}


def _write(path, pred):
    np.savez(path, **pred)
    return str(path)


def test_cli_json_equals_official(tmp_path, womd_sample_file, metric_cases_dir, capsys):
    out = tmp_path / "m.json"
    rc = main(["metrics", "--scenarios", str(womd_sample_file), "--predictions",
               str(metric_cases_dir / "const_velocity.npz"), "--json", str(out)])
    assert rc == 0
    assert "TYPE_VEHICLE_5" in capsys.readouterr().out
    report = json.loads(out.read_text())
    official = json.loads((metric_cases_dir / "const_velocity.official.json").read_text())
    for key, expected in official["breakdowns"].items():
        assert report["breakdowns"][key]["counts"] == expected["counts"]
        assert report["breakdowns"][key]["soft_mAP"] == pytest.approx(expected["soft_mAP"], abs=1e-5)
    for m, v in official["average"].items():
        assert report["average"][m] == pytest.approx(v, abs=1e-5)


def test_cli_missing_and_extra_agents_named(tmp_path, womd_sample_file, metric_cases_dir, capsys):
    pred = _load(metric_cases_dir)
    keep = pred["object_id"] != 1676
    bad = {k: v[keep] for k, v in pred.items()}
    bad["object_id"] = bad["object_id"].copy()
    bad["object_id"][0] = 999
    path = _write(tmp_path / "bad.npz", bad)
    out = tmp_path / "never.json"
    rc = main(["metrics", "--scenarios", str(womd_sample_file), "--predictions", path, "--json", str(out)])
    err = capsys.readouterr().err
    assert rc == 1 and not out.exists()
    assert "scenario 637f20cafde22ff8 object 1676" in err  # missing
    assert "object 999" in err and "not tracks_to_predict" in err  # extra
    assert f"scenario 637f20cafde22ff8 object {pred['object_id'][0]}" in err  # the one replaced by 999


def test_unknown_scenario_is_reported(tmp_path, womd_sample_file, metric_cases_dir, capsys):
    pred = _load(metric_cases_dir)
    pred = {k: np.concatenate([v, v[:1]]) for k, v in pred.items()}
    pred["scenario_id"] = pred["scenario_id"].astype("<U20")
    pred["scenario_id"][-1] = "no_such_scene"
    rc = main(["metrics", "--scenarios", str(womd_sample_file), "--predictions", _write(tmp_path / "p.npz", pred)])
    err = capsys.readouterr().err
    assert rc == 1 and "scenario no_such_scene object" in err and "(unknown scenario)" in err


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda p: p.update(trajectory=p["trajectory"][:, :, :30]), "80 or 16"),
        (lambda p: p.update(score=p["score"][:, :3]), "score must be"),
        (lambda p: p["trajectory"].__setitem__((1, 2, 3, 0), np.nan), "NaN"),
        (lambda p: p["score"].__setitem__((0, 0), np.inf), "score has NaN"),
        (lambda p: p["object_id"].__setitem__(1, p["object_id"][0]), "duplicated"),
        (lambda p: p.pop("score"), "missing key 'score'"),
    ],
)
def test_bad_predictions_rejected(tmp_path, metric_cases_dir, change, message):
    pred = _load(metric_cases_dir)
    change(pred)
    path = _write(tmp_path / "bad.npz", pred)
    with pytest.raises(PredictionsError) as info:
        read_predictions(path)
    assert message in str(info.value) and "bad.npz" in str(info.value)


def test_several_problems_listed_together(tmp_path, metric_cases_dir):
    pred = _load(metric_cases_dir)
    pred["trajectory"][0, 0, 0, 0] = np.nan
    pred["score"] = pred["score"][:, :2]
    with pytest.raises(PredictionsError) as info:
        read_predictions(_write(tmp_path / "bad.npz", pred))
    assert len(info.value.problems) == 2


def test_write_predictions_round_trip_and_atomic(tmp_path, metric_cases_dir):
    pred = _load(metric_cases_dir)
    path = tmp_path / "out" / "p.npz"
    write_predictions(path, pred["scenario_id"], pred["object_id"], pred["trajectory"], pred["score"])
    back = read_predictions(path)
    assert back["scenario_id"].tolist() == pred["scenario_id"].tolist()
    np.testing.assert_array_equal(back["trajectory"], pred["trajectory"])
    np.testing.assert_array_equal(back["score"], pred["score"])
    with pytest.raises(PredictionsError):
        write_predictions(tmp_path / "never.npz", pred["scenario_id"], pred["object_id"],
                          pred["trajectory"][..., :1], pred["score"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # nothing half-written
    assert [p.name for p in (tmp_path / "out").iterdir()] == ["p.npz"]
