"""`flows submit --ckpt C --data DIR`: the archive holds exactly what `flows predict` writes, at 2 Hz, for every target."""

from __future__ import annotations

import numpy as np
import pytest
from data_scene_factory import random_scene
from fit_utils import DEMO_CONFIG, make_data_root, tiny_overrides

from flows.cli import main
from flows.io.submission import read_submission, submission_to_predictions

NUM_VAL = 4


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    root = tmp_path_factory.mktemp("submit_ckpt")
    data = make_data_root(root / "data", num_train=4, num_val=NUM_VAL)
    run = root / "run"
    assert main(["fit", "--config", str(DEMO_CONFIG), *tiny_overrides(data, run), "trainer.max_steps=2"]) == 0
    ckpt = run / "export" / "flows.ckpt"
    assert ckpt.is_file()
    return data, ckpt


def _expected_targets() -> set[tuple[str, int]]:
    """(scenario_id, object_id) of every target of the val split, rebuilt from the scene generator (as make_data_root)."""
    want = set()
    for i in range(NUM_VAL):
        scene = random_scene(num_agents=10, num_targets=2, num_map=12, seed=1000 + i, scenario_id=f"va{i}")
        want |= {(scene["scenario_id"], int(o)) for o in scene["track_ids"][scene["target_index"]]}
    return want


def test_submit_ckpt_matches_predict(exported, tmp_path):
    data, ckpt = exported
    npz = tmp_path / "p.npz"
    assert main(["predict", "--ckpt", str(ckpt), "--data", str(data / "val"), "--out", str(npz)]) == 0
    out = tmp_path / "sub.tar.gz"
    assert main(["submit", "--ckpt", str(ckpt), "--data", str(data / "val"), "--out", str(out),
                 "--account-name", "acct@example.org", "--method-name", "flows-tiny", "--authors", "A", "B",
                 "--affiliation", "Lab", "--description", "d", "--num-model-parameters", "12k", "--uses-lidar-data", "false"]) == 0
    assert not list(tmp_path.glob("*.tmp*"))  # nothing half-written left behind

    shards = read_submission(out)
    assert len(shards) == 1
    sub = shards[0]
    assert sub.account_name == "acct@example.org" and sub.unique_method_name == "flows-tiny"
    assert list(sub.authors) == ["A", "B"] and sub.affiliation == "Lab" and sub.num_model_parameters == "12k"
    assert sub.submission_type == sub.MOTION_PREDICTION and not sub.uses_lidar_data and not sub.uses_camera_data

    got = submission_to_predictions(shards)
    keys = list(zip(got["scenario_id"].tolist(), got["object_id"].tolist(), strict=True))
    assert len(keys) == len(set(keys))
    assert set(keys) == _expected_targets()
    assert {s.scenario_id for s in sub.scenario_predictions} == {f"va{i}" for i in range(NUM_VAL)}

    with np.load(npz) as f:
        ref = {k: f[k] for k in ("scenario_id", "object_id", "trajectory", "score")}
    assert ref["trajectory"].shape[1:] == (6, 80, 2)
    row = {k: i for i, k in enumerate(zip(ref["scenario_id"].tolist(), ref["object_id"].tolist(), strict=True))}
    assert set(row) == set(keys)
    order = np.array([row[k] for k in keys])
    two_hz = ref["trajectory"][order][:, :, np.arange(4, 80, 5)]  # [R, 6, 16, 2]
    assert got["trajectory"].shape == two_hz.shape == (len(keys), 6, 16, 2)
    np.testing.assert_array_equal(got["trajectory"], two_hz.astype(np.float32))
    np.testing.assert_array_equal(got["score"], ref["score"][order].astype(np.float32))
    assert np.isfinite(got["trajectory"]).all()
