"""`flows synth oracle`: re-simulation reproduces the scenes, re-draws keep the history, modes, determinism, metrics.

Small scenes only (a few seconds in all). The oracle-vs-trained-model comparison is in bench/paper.py
(training a model here would be too slow); here the oracle is compared with constant velocity.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from data_prep.proto import scenario_pb2
from data_prep.synth.behaviour import CONTROL_NONE, CONTROL_STOP
from data_prep.synth.generate import CURRENT_INDEX, WARMUP, generate_batch, parse_scenario_id, write_synth
from data_prep.synth.hidden import RouteCache, own_draws, sample, scene_with, turn_options
from data_prep.synth.modes import choose_modes, spread
from data_prep.synth.oracle import OracleError, local_futures, observed, world_of
from data_prep.synth.traffic_sim import simulate
from flows.cli import main

CURRENT = WARMUP + CURRENT_INDEX


@pytest.fixture(scope="module")
def worlds():
    """Six scenes of seed 5 (generated as one batch) and their regenerated worlds."""
    out = []
    for payload, _ in generate_batch(5, list(range(6))):
        world, scenario = world_of(payload, "test")
        out.append((world, scenario, payload))
    return out


def _future_gt(scenario, row: int) -> tuple[np.ndarray, np.ndarray]:
    st = scenario.tracks[row].states
    xy = np.array([[s.center_x, s.center_y] for s in st])[CURRENT_INDEX + 1:]
    return xy, np.array([s.valid for s in st])[CURRENT_INDEX + 1:]


def test_scenario_id_names_seed_and_index_and_regeneration_is_byte_exact(worlds):
    for i, (world, scenario, payload) in enumerate(worlds):
        assert parse_scenario_id(scenario.scenario_id) == (5, i)
        assert world.payload == payload  # one scene alone = the same scene in a batch of six


def test_own_draws_reproduce_every_target_future(worlds):
    checked = 0
    for world, scenario, _ in worlds:
        rows = [t.track_index for t in scenario.tracks_to_predict]
        local = local_futures(world, [own_draws(world)], rows)[0]
        pred = observed(world, rows, local, noise="recorded")
        for r, row in enumerate(rows):
            gt, valid = _future_gt(scenario, row)
            assert np.abs(pred[r] - gt)[valid].max() < 1e-6
            checked += 1
    assert checked >= 20


def test_redrawn_choices_change_only_the_future(worlds):
    changed = 0
    for world, scenario, _ in worlds[:4]:
        routes = RouteCache(world)
        draws, stats = sample(world, 8, np.random.default_rng(1), routes=routes)
        assert stats["fallback"] == 0
        scenes = [scene_with(world, d, routes) for d in draws]
        # the whole scene simulated again from step 0 with the re-drawn choices
        full = simulate(scenes, len(world.times), WARMUP)
        rows = [t.track_index for t in scenario.tracks_to_predict]
        from_state = local_futures(world, draws, rows, routes)
        hist = slice(WARMUP, CURRENT + 1)
        nv = len(world.sim.agents)
        for m, (sc, res) in enumerate(zip(scenes, full, strict=True)):
            assert np.abs(res.xy[:, hist] - world.result.xy[:, hist]).max() < 1e-6
            assert np.abs(sc.pedestrians.xy[:, hist] - world.sim.pedestrians.xy[:, hist]).max(initial=0.0) < 1e-6
            for r, row in enumerate(rows):
                obj = world.observation.order[row]
                if obj < nv:  # re-simulating from the current state = simulating it all again
                    assert np.abs(from_state[m, r] - res.xy[obj, CURRENT + 1:]).max() < 1e-6
            changed += int(np.abs(res.xy[:, CURRENT + 1:] - world.result.xy[:, CURRENT + 1:]).max() > 0.5)
    assert changed > 0  # some choice did matter


def _find(kind: str, indices):
    """A vehicle target of seed 21 with a forced route and no hidden stop (`forced`), or with three legal turns
    at a 4-way intersection whose recorded future clears it (`three`)."""
    for index in indices:
        payload, _ = generate_batch(21, [index])[0]
        world, scenario = world_of(payload)
        options = turn_options(world, RouteCache(world))
        state = world.result.state
        nv = len(world.sim.agents)
        for t in scenario.tracks_to_predict:
            j = world.observation.order[t.track_index]
            if j >= nv or world.sim.agents[j].kind != "vehicle":
                continue
            ag = world.sim.agents[j]
            if kind == "forced" and len(options[j][0]) == 1 and (
                    ag.control == CONTROL_NONE or (ag.control == CONTROL_STOP and state.released[0, j])):
                return world, t.track_index, j
            s_end = world.result.s[j, -1]
            if (kind == "three" and len(world.net.arms) == 4 and len(options[j][0]) == 3
                    and s_end > ag.route.s_exit + 5.0):
                return world, t.track_index, j
    raise AssertionError(f"no {kind} target in scenes {list(indices)} of seed 21")


def test_forced_target_has_one_future_and_a_three_way_target_three_groups():
    world, row, j = _find("forced", range(30))
    fut = local_futures(world, sample(world, 32, np.random.default_rng(0), only={j})[0], [row])[:, 0]
    assert np.linalg.norm(fut - fut[:1], axis=-1).max() < 0.02
    traj, score = choose_modes(fut)
    assert score[0] == pytest.approx(1.0) and np.all(score[1:] == 0.0)

    world, row, j = _find("three", (6, 16, 59, 82))  # (scenes of seed 21 with such a target, found by a scan)
    draws = sample(world, 48, np.random.default_rng(0), only={j})[0]
    fut = local_futures(world, draws, [row])[:, 0]
    turns = np.array([world.net.lanes[d.connectors[j]].turn for d in draws])
    assert set(turns) == {"left", "straight", "right"}
    end = fut[:, -1]
    centres = {t: end[turns == t].mean(0) for t in set(turns)}
    for t, c in centres.items():  # three tight groups, far apart
        assert np.linalg.norm(end[turns == t] - c, axis=-1).max() < 3.0
        assert min(np.linalg.norm(c - centres[u]) for u in centres if u != t) > 8.0
    traj, score = choose_modes(fut)
    assert np.count_nonzero(score > 0.05) >= 3 and score.sum() == pytest.approx(1.0)
    assert spread(fut, traj) < 1.0


def test_cli_is_deterministic_and_beats_constant_velocity(tmp_path, capsys):
    from flows.demo import constant_velocity_predictions
    from flows.io.predictions import write_predictions

    write_synth(tmp_path / "val", 4, seed=3)
    files = str(tmp_path / "val" / "*.tfrecord")
    args = ["synth", "oracle", "--scenarios", files, "--samples", "8", "--no-progress"]
    assert main([*args, "--out", str(tmp_path / "a.npz"), "--report", str(tmp_path / "a.json")]) == 0
    assert main([*args, "--out", str(tmp_path / "b.npz"), "--workers", "2"]) == 0
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()
    report = json.loads((tmp_path / "a.json").read_text())
    assert report["scenes"] == 4 and report["spread_8s_m"] >= 0.0
    cv = constant_velocity_predictions([str(p) for p in (tmp_path / "val").glob("*.tfrecord")])
    write_predictions(tmp_path / "cv.npz", **cv)
    out = {}
    for name in ("a", "cv"):
        assert main(["metrics", "--scenarios", *map(str, (tmp_path / "val").glob("*.tfrecord")),
                     "--predictions", str(tmp_path / f"{name}.npz"), "--json", str(tmp_path / f"{name}_m.json")]) == 0
        out[name] = json.loads((tmp_path / f"{name}_m.json").read_text())["average"]
    assert out["a"]["minADE"] < 0.5 * out["cv"]["minADE"]
    assert out["a"]["mAP"] > out["cv"]["mAP"] + 0.2


def test_non_synthetic_scenario_is_a_one_line_error(tmp_path, capsys):
    from data_prep.tfrecord import write_records

    scenario = scenario_pb2.Scenario.FromString(generate_batch(5, [0])[0][0])
    scenario.tracks[0].states[3].center_x += 1.0  # no longer the scene its id names
    write_records(tmp_path / "edited.tfrecord", [scenario.SerializeToString()])
    rc = main(["synth", "oracle", "--scenarios", str(tmp_path / "edited.tfrecord"), "--out", str(tmp_path / "o.npz")])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and "\n" not in err and "edited.tfrecord record 0" in err and "not flows synth scene 0 of seed 5" in err
    scenario.scenario_id = "womd-scene"
    write_records(tmp_path / "womd.tfrecord", [scenario.SerializeToString()])
    with pytest.raises(OracleError, match="womd.tfrecord.*not a flows synth id"):
        world_of(scenario.SerializeToString(), str(tmp_path / "womd.tfrecord"))
    assert not (tmp_path / "o.npz").exists()
