"""Synthetic WOMD-format scenes (the built-in demo data).

`flows synth --out DIR --num-scenes N --seed S [--shards K] [--workers W]` writes `DIR/synth-0000k-of-0000K.tfrecord`
files of real `Scenario` protos that go through `flows prep` like WOMD. Python API:
`generate_scenarios(num_scenes, seed)` yields parsed protos, `generate_scene(seed, index)` gives one
scene and its generator ground truth (`SceneInfo`), `write_synth(out, num_scenes, seed, shards, workers)`.
Scene `index` depends only on (seed, index), so sharding and batching never change the bytes.

Files, one concept each: `road_network` (4-way / T intersections, lanes, lines, edges, crosswalks,
stop signs), `traffic_lights` (signal plan), `behaviour` (routes, turn choice, IDM terms, yellow
choice), `kinematics` (bicycle model, pure pursuit, curve-speed profile), `traffic_sim` (lock-step
simulation, in named steps; `simulate_from` continues a captured state), `pedestrians` (draw, then move),
`scenario_builder` (wire format), `generate` (scenes, shards; scenario_id = seed and index, `regenerate`),
and the oracle predictor (`flows synth oracle`): `hidden` (the choices a history cannot reveal and their
re-draws), `oracle` (re-simulation of a scene M times), `modes` (6 trajectories and scores from M futures).
"""

from data_prep.synth.generate import generate_scenarios, generate_scene, write_synth

__all__ = ["generate_scenarios", "generate_scene", "write_synth"]
