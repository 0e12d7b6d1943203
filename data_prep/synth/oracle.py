"""The oracle predictor of synthetic scenes: re-simulate each scene M times from its current state.

For a `flows synth` scene (its scenario_id names seed and index, `generate.parse_scenario_id`) the
oracle regenerates the scene with everything the generator knew (`generate.regenerate`, checked
byte for byte against the given scenario), draws M joint values of the choices its history cannot
reveal (`hidden`: turns, yellow-light choices, stop-sign waits, pedestrians' crossing choices and
waits, standing jitter), and continues the simulation from the state at the current step for each
(other agents react as in the simulator). Every target's M futures become 6 trajectories and scores
(`modes.choose_modes`). Predicted positions add the mean of the measurement noise's future (AR(1):
rho^k times the current step's noise), then go to the global frame.

Scenes are independent and seeded by (seed, scene seed, scene index): `oracle_files` gives the same
arrays for any number of workers.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from data_prep.proto import scenario_pb2
from data_prep.synth.generate import (
    CURRENT_INDEX,
    NOISE_RHO,
    NUM_STEPS,
    WARMUP,
    SceneWorld,
    parse_scenario_id,
    regenerate,
)
from data_prep.synth.hidden import CURRENT, HiddenDraws, RouteCache, sample, scene_with
from data_prep.synth.modes import NUM_MODES, choose_modes, spread
from data_prep.synth.traffic_sim import simulate_from

FUTURE = NUM_STEPS - CURRENT_INDEX - 1  # 80 predicted steps
STREAM = 0x0AC1E  # keeps the oracle's random stream apart from the generator's ([seed, index], [seed, index, 1])


class OracleError(ValueError):
    """A scenario the oracle cannot re-simulate; the message names the source and the scenario."""


@dataclass
class SceneForecast:
    """The oracle's predictions for one scene's targets."""

    scenario_id: str
    object_id: np.ndarray  # [R]
    object_type: np.ndarray  # [R] WOMD codes
    trajectory: np.ndarray  # [R, 6, 80, 2] global frame
    score: np.ndarray  # [R, 6]
    spread: np.ndarray  # [R] m: mean distance at 8 s of the M futures to their nearest chosen trajectory
    stats: dict[str, int] = field(default_factory=dict)


def world_of(payload: bytes, source: str = "scenario") -> tuple[SceneWorld, scenario_pb2.Scenario]:
    """Regenerate the synthetic scene a serialised Scenario is, or raise OracleError naming `source`."""
    scenario = scenario_pb2.Scenario.FromString(payload)
    try:
        seed, index = parse_scenario_id(scenario.scenario_id)
    except ValueError as err:
        raise OracleError(f"{source}: {err}") from err
    world = regenerate(seed, index)
    if world.payload != payload:
        raise OracleError(f"{source}: scenario {scenario.scenario_id} is not flows synth scene {index} of seed {seed} "
                          "(regenerating it gives other bytes): the oracle only re-simulates synthetic scenes "
                          "written by this version of `flows synth`")
    return world, scenario


def local_futures(world: SceneWorld, draws: list[HiddenDraws], rows: Sequence[int],
                  routes: RouteCache | None = None) -> np.ndarray:
    """Noise-free futures [M, len(rows), 80, 2] (local frame) of the given track rows, one per joint draw."""
    routes = routes or RouteCache(world)
    scenes = [scene_with(world, d, routes) for d in draws]
    state = world.result.state.select([0] * len(draws))
    results = simulate_from(scenes, state, CURRENT, len(world.times), WARMUP)
    nv = len(world.sim.agents)
    npd = world.sim.pedestrians.xy.shape[0]
    out = np.zeros((len(draws), len(rows), FUTURE, 2))
    for m, (sc, res) in enumerate(zip(scenes, results, strict=True)):
        for r, row in enumerate(rows):
            obj = world.observation.order[row]
            if obj < nv:
                out[m, r] = res.xy[obj, 1:]
            elif obj < nv + npd:
                out[m, r] = sc.pedestrians.xy[obj - nv, CURRENT + 1:]
            else:  # a parked car stays where it is
                out[m, r] = _parked_xy(world, obj)
    return out


def _parked_xy(world: SceneWorld, obj: int) -> np.ndarray:
    """Noise-free position of a parked car: the recorded one minus its noise at the current step."""
    scenario = scenario_pb2.Scenario.FromString(world.payload)
    row = world.observation.order.index(obj)
    st = scenario.tracks[row].states[CURRENT_INDEX]
    local = _to_local(world, np.array([st.center_x, st.center_y]))
    return local - world.observation.noise_xy[obj, CURRENT_INDEX]


def _to_local(world: SceneWorld, p: np.ndarray) -> np.ndarray:
    f = world.observation.frame
    c, s = np.cos(f.phi), np.sin(f.phi)
    return (p - f.origin) @ np.array([[c, -s], [s, c]])


def observed(world: SceneWorld, rows: Sequence[int], local: np.ndarray, noise: str = "expected") -> np.ndarray:
    """Local noise-free futures [..., R, 80, 2] -> global positions with the measurement noise's mean or recorded value."""
    obs = world.observation
    objs = [obs.order[r] for r in rows]
    if noise == "expected":
        k = np.arange(1, FUTURE + 1)
        add = NOISE_RHO ** k[None, :, None] * obs.noise_xy[objs, CURRENT_INDEX][:, None]  # [R, 80, 2]
    elif noise == "recorded":
        add = obs.noise_xy[objs, CURRENT_INDEX + 1:]
    else:
        raise ValueError(f"noise must be 'expected' or 'recorded', got {noise!r}")
    return obs.frame.to_global(local + add)


def forecast_scene(payload: bytes, samples: int, seed: int, source: str = "scenario") -> SceneForecast:
    """The oracle's 6 trajectories and scores for every target of one serialised synthetic Scenario."""
    if samples < 1:
        raise ValueError(f"samples must be >= 1, got {samples}")
    world, scenario = world_of(payload, source)
    rng = np.random.default_rng([STREAM, seed, world.seed, world.index])
    routes = RouteCache(world)
    draws, stats = sample(world, samples, rng, routes=routes)
    rows = [t.track_index for t in scenario.tracks_to_predict]
    local = local_futures(world, draws, rows, routes)  # [M, R, 80, 2]
    traj = np.zeros((len(rows), NUM_MODES, FUTURE, 2))
    score = np.zeros((len(rows), NUM_MODES))
    spreads = np.zeros(len(rows))
    for r in range(len(rows)):
        traj[r], score[r] = choose_modes(local[:, r])
        spreads[r] = spread(local[:, r], traj[r])
    glob = observed(world, rows, traj.transpose(1, 0, 2, 3)).transpose(1, 0, 2, 3)
    return SceneForecast(scenario.scenario_id, np.array([scenario.tracks[r].id for r in rows], dtype=np.int64),
                         np.array([scenario.tracks[r].object_type for r in rows], dtype=np.int64), glob, score,
                         spreads, stats)


def _job(item: tuple[bytes, int, int, str]) -> SceneForecast:
    payload, samples, seed, source = item
    return forecast_scene(payload, samples, seed, source)


def iter_payloads(paths: Sequence[str | os.PathLike]) -> Iterable[tuple[bytes, str]]:
    """(serialised Scenario, 'FILE record i') of every scenario of the files (val-style checks)."""
    from data_prep.scenarios import iter_scenarios

    for path in paths:
        for record, _ in iter_scenarios(path, split="val"):
            yield record.data, f"{path} record {record.index}"


def oracle_files(paths: Sequence[str | os.PathLike], samples: int, seed: int = 0, workers: int = 1,
                 progress: bool = False) -> dict:
    """Oracle predictions for every scenario of the files: contracts §6 arrays plus `object_type`, `spread`, `stats`."""
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    items = [(payload, samples, seed, source) for payload, source in iter_payloads(paths)]
    from tqdm import tqdm

    bar = tqdm(total=len(items), desc="oracle", unit="scene", disable=not progress)
    out: list[SceneForecast] = []
    try:
        if workers == 1:
            for item in items:
                out.append(_job(item))
                bar.update()
        else:
            from concurrent.futures import ProcessPoolExecutor

            with ProcessPoolExecutor(max_workers=workers) as pool:
                for res in pool.map(_job, items, chunksize=1):
                    out.append(res)
                    bar.update()
    finally:
        bar.close()
    cat = (lambda key, shape: np.concatenate([getattr(f, key) for f in out]) if out else np.zeros(shape))  # noqa: E731
    stats = {k: int(sum(f.stats.get(k, 0) for f in out)) for k in ("rejected", "fallback")}
    return {
        "scenario_id": np.array([f.scenario_id for f in out for _ in f.object_id], dtype=str),
        "object_id": cat("object_id", (0,)).astype(np.int64),
        "trajectory": cat("trajectory", (0, NUM_MODES, FUTURE, 2)),
        "score": cat("score", (0, NUM_MODES)),
        "object_type": cat("object_type", (0,)).astype(np.int64),
        "spread": cat("spread", (0,)),
        "stats": {**stats, "scenes": len(out), "samples": samples},
    }
