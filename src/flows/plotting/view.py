"""One scene as plain arrays for the drawer: from a Scenario proto or a prepared scene (global frame), or a batch.

Every source gives the same `SceneView`, so `flows plot`, the training callback and `flows report`
draw with one drawer (`flows.plotting.scene`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from data_prep.womd import CROSSWALK, DRIVEWAY, ROAD_EDGE_BASE, ROAD_LINE_BASE, SPEED_BUMP, STOP_SIGN
from flows.model.frames import gather_target_pose, target_to_scene

# agent_features columns (docs/contracts.md section 9) and the current history step
_LENGTH, _WIDTH = 9, 10
_CURRENT = 10
TYPE_NAMES = {0: "UNSET", 1: "VEHICLE", 2: "PEDESTRIAN", 3: "CYCLIST", 4: "OTHER"}


@dataclass
class SceneView:
    """A scene to draw; every position in one frame (global or scene), in metres."""

    scenario_id: str
    map_polylines: list[np.ndarray]  # each [P, 2]
    map_types: np.ndarray  # [M] codes of docs/contracts.md section 1
    history: np.ndarray  # [A, H, 2]
    history_valid: np.ndarray  # [A, H] bool
    agent_box: np.ndarray  # [A, 5] x, y, heading, length, width at the current step
    agent_box_valid: np.ndarray  # [A] bool
    agent_type: np.ndarray  # [A] WOMD object type codes
    target_agent: np.ndarray  # [N] rows of the agent arrays
    target_ids: list[int]  # [N] Track.id
    gt_future: np.ndarray  # [N, T, 2]
    gt_valid: np.ndarray  # [N, T] bool
    modes: np.ndarray | None = None  # [N, K, T, 2]
    probability: np.ndarray | None = None  # [N, K], each row sums to 1

    @property
    def num_targets(self) -> int:
        """Targets (the agents with predictions) of the scene."""
        return len(self.target_agent)

    def target_pose(self, n: int) -> np.ndarray:
        """(x, y, heading) of target `n` at the current step."""
        return self.agent_box[self.target_agent[n], :3]


def normalise_scores(score: np.ndarray) -> np.ndarray:
    """Scores [N, K] -> probabilities (each row divided by its sum; uniform where a row sums to 0)."""
    score = np.clip(np.asarray(score, dtype=np.float64), 0.0, None)
    total = score.sum(axis=-1, keepdims=True)
    return np.where(total > 0, score / np.where(total > 0, total, 1.0), 1.0 / score.shape[-1])


def target_errors(view: SceneView) -> tuple[np.ndarray, np.ndarray]:
    """(minADE [N], minFDE [N]) in metres over each target's valid ground-truth steps (NaN without modes or GT).

    ADE: mean over the valid steps of the distance to the ground truth, best mode; FDE: the distance
    at the last valid step, best mode (at the full 10 Hz rate; the official metrics also threshold
    by horizon, `flows validate` reports those)."""
    n = view.num_targets
    ade, fde = np.full(n, np.nan), np.full(n, np.nan)
    if view.modes is None:
        return ade, fde
    gt, gt_valid = aligned_ground_truth(view.gt_future, view.gt_valid, view.modes.shape[2])
    for i in range(n):
        valid = gt_valid[i]
        if not valid.any():
            continue
        dist = np.linalg.norm(view.modes[i] - gt[i, None], axis=-1)  # [K, T]
        ade[i] = dist[:, valid].mean(axis=1).min()
        fde[i] = dist[:, np.nonzero(valid)[0][-1]].min()
    return ade, fde


def aligned_ground_truth(gt: np.ndarray, valid: np.ndarray, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Ground truth [N, 80, 2] / [N, 80] at the predictions' `steps` (80 at 10 Hz, or 16 at 2 Hz: steps 15, 20, ..., 90)."""
    if gt.shape[1] == steps:
        return gt, valid
    if steps == 0 or gt.shape[1] % steps:
        raise ValueError(f"predictions of {steps} steps do not divide a ground truth of {gt.shape[1]} steps")
    stride = gt.shape[1] // steps
    return gt[:, stride - 1 :: stride], valid[:, stride - 1 :: stride]


def _points(poly) -> np.ndarray:
    return np.array([[p.x, p.y] for p in poly], dtype=np.float64).reshape(-1, 2)


def _map_of(scenario) -> tuple[list[np.ndarray], list[int]]:
    polylines, types = [], []
    for feature in scenario.map_features:
        kind = feature.WhichOneof("feature_data")
        if kind == "lane":
            polylines.append(_points(feature.lane.polyline))
            types.append(int(feature.lane.type))
        elif kind == "road_line":
            polylines.append(_points(feature.road_line.polyline))
            types.append(ROAD_LINE_BASE + int(feature.road_line.type))
        elif kind == "road_edge":
            polylines.append(_points(feature.road_edge.polyline))
            types.append(ROAD_EDGE_BASE + int(feature.road_edge.type))
        elif kind in ("crosswalk", "speed_bump", "driveway"):
            pts = _points(getattr(feature, kind).polygon)
            polylines.append(np.concatenate([pts, pts[:1]]) if len(pts) else pts)
            types.append({"crosswalk": CROSSWALK, "speed_bump": SPEED_BUMP, "driveway": DRIVEWAY}[kind])
        elif kind == "stop_sign":
            p = feature.stop_sign.position
            polylines.append(np.array([[p.x, p.y]], dtype=np.float64))
            types.append(STOP_SIGN)
    return polylines, types


def from_scenario(scenario, object_ids: Sequence[int], trajectory: np.ndarray | None = None,
                  score: np.ndarray | None = None) -> SceneView:
    """A Scenario proto (global frame) with the predictions of `object_ids` (trajectory [N, K, T, 2] global)."""
    polylines, types = _map_of(scenario)
    current = int(scenario.current_time_index)
    tracks = list(scenario.tracks)
    history = np.array([[[s.center_x, s.center_y] for s in t.states[: current + 1]] for t in tracks]).reshape(len(tracks), -1, 2)
    history_valid = np.array([[s.valid for s in t.states[: current + 1]] for t in tracks], dtype=bool).reshape(len(tracks), -1)
    box = np.zeros((len(tracks), 5))
    box_valid = np.zeros(len(tracks), dtype=bool)
    for a, t in enumerate(tracks):
        valid = [i for i, s in enumerate(t.states[: current + 1]) if s.valid]
        if valid:  # the current step, else the last valid history step (as agent_pose)
            s = t.states[valid[-1]]
            box[a] = (s.center_x, s.center_y, s.heading, s.length, s.width)
            box_valid[a] = True
    rows = {t.id: a for a, t in enumerate(tracks)}
    missing = [o for o in object_ids if o not in rows]
    if missing:
        raise ValueError(f"scenario {scenario.scenario_id}: no track with object id {missing}")
    target = np.array([rows[o] for o in object_ids], dtype=np.int64)
    future = np.array([[[s.center_x, s.center_y] for s in tracks[a].states[current + 1 :]] for a in target])
    future_valid = np.array([[s.valid for s in tracks[a].states[current + 1 :]] for a in target], dtype=bool)
    return SceneView(
        scenario_id=str(scenario.scenario_id), map_polylines=polylines, map_types=np.asarray(types, dtype=np.int64),
        history=history, history_valid=history_valid, agent_box=box, agent_box_valid=box_valid,
        agent_type=np.array([t.object_type for t in tracks], dtype=np.int64), target_agent=target,
        target_ids=[int(o) for o in object_ids], gt_future=future.reshape(len(target), -1, 2),
        gt_valid=future_valid.reshape(len(target), -1),
        modes=None if trajectory is None else np.asarray(trajectory, dtype=np.float64),
        probability=None if score is None else normalise_scores(score))


def from_dump(scene: dict, object_ids: Sequence[int], trajectory: np.ndarray | None = None,
              score: np.ndarray | None = None) -> SceneView:
    """A prepared scene in the global frame (`data_prep.dump.scene_to_global`) with the predictions of `object_ids`
    (trajectory [N, K, T, 2] global): the view `from_scenario` gives of its proto, the map as the split's segments."""
    point_valid = np.asarray(scene["map_point_valid"], dtype=bool)  # [M, P]
    points = np.asarray(scene["map_points_xy"], dtype=np.float64)  # [M, P, 2]
    segments = np.nonzero(point_valid.any(axis=1))[0]
    history = np.asarray(scene["history_xy"], dtype=np.float64)  # [A, 11, 2]
    history_valid = np.asarray(scene["history_valid"], dtype=bool)  # [A, 11]
    box = np.zeros((len(history), 5))
    box_valid = history_valid.any(axis=1)
    for a in np.nonzero(box_valid)[0]:  # the current step, else the last valid history step (as agent_pose)
        t = np.nonzero(history_valid[a])[0][-1]
        box[a] = (*history[a, t], scene["history_heading"][a, t], *scene["history_size"][a, t, :2])
    targets = {int(t): i for i, t in enumerate(np.asarray(scene["target_track_ids"]).tolist())}
    missing = [o for o in object_ids if int(o) not in targets]
    if missing:
        raise ValueError(f"scenario {scene['scenario_id']}: no target with object id {missing}")
    rows = np.array([targets[int(o)] for o in object_ids], dtype=np.int64)
    return SceneView(
        scenario_id=str(scene["scenario_id"]), map_polylines=[points[m][point_valid[m]] for m in segments],
        map_types=np.asarray(scene["map_types"], dtype=np.int64)[segments], history=history,
        history_valid=history_valid, agent_box=box, agent_box_valid=box_valid,
        agent_type=np.asarray(scene["object_types"], dtype=np.int64),
        target_agent=np.asarray(scene["target_index"], dtype=np.int64)[rows], target_ids=[int(o) for o in object_ids],
        gt_future=np.asarray(scene["future_xy"], dtype=np.float64)[rows].reshape(len(rows), -1, 2),
        gt_valid=np.asarray(scene["future_valid"], dtype=bool)[rows].reshape(len(rows), -1),
        modes=None if trajectory is None else np.asarray(trajectory, dtype=np.float64),
        probability=None if score is None else normalise_scores(score))


def _local_to_scene(local_xy: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
    """local_xy [R, P, 2] in the frames of pose [R, 3] -> scene frame, float64."""
    return target_to_scene(local_xy[None], pose[None])[0]


def from_batch(batch: dict, out: dict | None, b: int) -> SceneView:
    """Scene `b` of a batch (docs/contracts.md section 4; scene frame) with its `predict` output `out`."""
    def get(key: str) -> torch.Tensor:
        return batch[key][b].detach().cpu()

    maps = get("map_mask").bool()
    rows = torch.nonzero(maps).flatten()
    segments = _local_to_scene(get("map_features")[rows][..., :2].float(), get("map_pose")[rows].float())  # [M', P, 2]
    point_valid = get("map_point_valid").bool()[rows]
    agents = get("agent_mask").bool()
    pose = get("agent_pose").double()  # [A, 3]
    features = get("agent_features").float()
    history = _local_to_scene(features[..., :2], pose)  # [A, 11, 2]
    agent_valid = get("agent_valid").bool() & agents[:, None]
    box = torch.cat([pose, features[:, _CURRENT, _LENGTH : _WIDTH + 1].double()], dim=-1)  # [A, 5]
    targets = get("target_mask").bool()
    index = get("target_index")[targets]
    tpose = gather_target_pose(batch["agent_pose"][b : b + 1].detach().cpu(), batch["target_index"][b : b + 1].detach().cpu())[0]
    gt = target_to_scene(get("target_future").float()[None], tpose[None])[0][targets]  # [N, T, 2]
    modes = probability = None
    if out is not None:
        modes = target_to_scene(out["trajectory"][b : b + 1].detach().float().cpu(), tpose[None])[0][targets].numpy()
        probability = normalise_scores(out["score"][b].detach().float().cpu()[targets].numpy())
    return SceneView(
        scenario_id=str(batch["scenario_id"][b]), map_polylines=[segments[m][point_valid[m]].numpy() for m in range(len(rows))],
        map_types=get("map_type")[rows].numpy().astype(np.int64), history=history.numpy(),
        history_valid=agent_valid.numpy(), agent_box=box.numpy(), agent_box_valid=agents.numpy(),  # agent_pose: the last valid step
        agent_type=get("agent_type").numpy().astype(np.int64), target_agent=index.numpy().astype(np.int64),
        target_ids=[int(v) for v in get("target_ids")[targets].tolist()], gt_future=gt.numpy(),
        gt_valid=get("target_future_valid").bool()[targets].numpy(), modes=modes, probability=probability)
