"""Draw one scene from plain arrays: map polylines, histories, ground truth, modes coloured by probability."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from data_prep.womd import CROSSWALK, ROAD_EDGE_BASE, ROAD_LINE_BASE, STOP_SIGN
from flows.model.frames import gather_target_pose, target_to_scene

# Line styles per map kind: lane centres light, road edges dark, crosswalks filled.
MAP_STYLE = {
    "lane": {"color": "0.75", "lw": 0.6, "ls": "--"},
    "road_line": {"color": "0.55", "lw": 0.7, "ls": "-"},
    "road_edge": {"color": "0.15", "lw": 1.0, "ls": "-"},
    "crosswalk": {"color": "tab:olive", "lw": 0.8, "ls": "-"},
}


def draw_scene(
    ax: Any,
    map_polylines: Sequence[np.ndarray],  # each [P, 2]
    map_kinds: Sequence[str],  # "lane" | "road_line" | "road_edge" | "crosswalk"
    history: np.ndarray,  # [A, H, 2]
    history_valid: np.ndarray,  # [A, H] bool
    gt_future: np.ndarray,  # [N, T, 2] targets' GT
    gt_valid: np.ndarray,  # [N, T] bool
    modes: np.ndarray | None = None,  # [N, K, T', 2]
    probability: np.ndarray | None = None,  # [N, K]
    title: str | None = None,
    colorbar: bool = True,
) -> None:
    """Draw a scene on matplotlib axes; every array is in one frame (scene or global)."""
    import matplotlib
    import matplotlib.cm as cm
    import matplotlib.colors as mcolors

    for pts, kind in zip(map_polylines, map_kinds, strict=True):
        pts = np.asarray(pts)
        if len(pts) < 2:
            continue
        style = MAP_STYLE.get(kind, MAP_STYLE["lane"])
        if kind == "crosswalk":
            ax.fill(pts[:, 0], pts[:, 1], color=style["color"], alpha=0.25, zorder=1)
        ax.plot(pts[:, 0], pts[:, 1], zorder=1, **style)
    for a in range(len(history)):
        pts = history[a][history_valid[a]]
        if len(pts):
            ax.plot(pts[:, 0], pts[:, 1], color="tab:blue", lw=1.0, zorder=3)
            ax.scatter(pts[-1:, 0], pts[-1:, 1], s=6, color="tab:blue", zorder=4)
    norm = mcolors.Normalize(vmin=0.0, vmax=1.0)
    cmap = matplotlib.colormaps["plasma"]
    for n in range(len(gt_future)):
        pts = gt_future[n][gt_valid[n]]
        if len(pts):
            ax.plot(pts[:, 0], pts[:, 1], color="tab:green", lw=2.0, zorder=5, label="ground truth" if n == 0 else None)
        if modes is None:
            continue
        prob = probability[n] if probability is not None else np.full(modes.shape[1], 1.0 / modes.shape[1])
        for k in np.argsort(prob):  # most probable drawn last, on top
            ax.plot(modes[n, k, :, 0], modes[n, k, :, 1], color=cmap(norm(float(prob[k]))), lw=1.4,
                    alpha=0.9, zorder=6)
            ax.scatter(modes[n, k, -1:, 0], modes[n, k, -1:, 1], s=10, color=cmap(norm(float(prob[k]))), zorder=7)
    if modes is not None and colorbar:
        ax.figure.colorbar(cm.ScalarMappable(norm=norm, cmap=cmap), ax=ax, fraction=0.04, label="mode probability")
    ax.set_aspect("equal")
    if title:
        ax.set_title(title, fontsize=8)


def scenario_arrays(scenario, object_ids: Sequence[int]) -> dict:
    """Arrays for `draw_scene` from a Scenario proto (global frame), targets in `object_ids` order."""
    polylines, kinds = [], []
    for feature in scenario.map_features:
        kind = feature.WhichOneof("feature_data")
        if kind in ("lane", "road_line", "road_edge"):
            poly = getattr(feature, kind).polyline
            polylines.append(np.array([[p.x, p.y] for p in poly], dtype=np.float64).reshape(-1, 2))
            kinds.append(kind)
        elif kind == "crosswalk":
            poly = feature.crosswalk.polygon
            pts = np.array([[p.x, p.y] for p in poly], dtype=np.float64).reshape(-1, 2)
            polylines.append(np.concatenate([pts, pts[:1]]) if len(pts) else pts)
            kinds.append(kind)
    current = scenario.current_time_index
    history = np.array([[[s.center_x, s.center_y] for s in t.states[: current + 1]] for t in scenario.tracks])
    history_valid = np.array([[s.valid for s in t.states[: current + 1]] for t in scenario.tracks], dtype=bool)
    by_id = {t.id: t for t in scenario.tracks}
    missing = [o for o in object_ids if o not in by_id]
    if missing:
        raise ValueError(f"scenario {scenario.scenario_id}: no track with object id {missing}")
    future = np.array([[[s.center_x, s.center_y] for s in by_id[o].states[current + 1 :]] for o in object_ids])
    future_valid = np.array([[s.valid for s in by_id[o].states[current + 1 :]] for o in object_ids], dtype=bool)
    return {"map_polylines": polylines, "map_kinds": kinds, "history": history, "history_valid": history_valid,
            "gt_future": future.reshape(len(object_ids), -1, 2), "gt_valid": future_valid.reshape(len(object_ids), -1)}


def dump_arrays(scene: dict, object_ids: Sequence[int]) -> dict:
    """Arrays for `draw_scene` from a prepared scene in the global frame (`data_prep.dump.scene_to_global`),
    targets in `object_ids` order (the same drawing as `scenario_arrays` of its proto, from the shards)."""
    valid = np.asarray(scene["map_point_valid"], dtype=bool)
    points = np.asarray(scene["map_points_xy"], dtype=np.float64)
    polylines = [points[m][valid[m]] for m in range(len(points)) if valid[m].any()]
    kinds = [map_kind(int(scene["map_types"][m])) for m in range(len(points)) if valid[m].any()]
    targets = {int(t): i for i, t in enumerate(np.asarray(scene["target_track_ids"]).tolist())}
    missing = [o for o in object_ids if int(o) not in targets]
    if missing:
        raise ValueError(f"scenario {scene['scenario_id']}: no target with object id {missing}")
    rows = [targets[int(o)] for o in object_ids]
    return {"map_polylines": polylines, "map_kinds": kinds, "history": np.asarray(scene["history_xy"], dtype=np.float64),
            "history_valid": np.asarray(scene["history_valid"], dtype=bool),
            "gt_future": np.asarray(scene["future_xy"], dtype=np.float64)[rows].reshape(len(rows), -1, 2),
            "gt_valid": np.asarray(scene["future_valid"], dtype=bool)[rows].reshape(len(rows), -1)}


def map_kind(code: int) -> str:
    """A map type code (docs/contracts.md section 1) -> its MAP_STYLE kind."""
    if ROAD_LINE_BASE <= code < ROAD_EDGE_BASE:
        return "road_line"
    if ROAD_EDGE_BASE <= code < STOP_SIGN:
        return "road_edge"
    return "crosswalk" if code == CROSSWALK else "lane"


def _local_to_scene(local_xy: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
    """local_xy [R, P, 2] in the frames of pose [R, 3] -> scene frame, float64."""
    return target_to_scene(local_xy[None], pose[None])[0]


def batch_arrays(batch: dict, out: dict, b: int) -> dict:
    """Arrays for `draw_scene` (scene frame) of scene `b` of a batch (contracts §4) and its `predict` output."""
    cpu = {k: v[b].detach().float().cpu() if torch.is_tensor(v) and v.is_floating_point() else v[b]
           for k, v in batch.items() if k != "gt" and torch.is_tensor(v)}
    maps = cpu["map_mask"].cpu().bool()
    segments = _local_to_scene(cpu["map_features"][..., :2], cpu["map_pose"])  # [M, P, 2]
    valid_points = cpu["map_point_valid"].cpu().bool()
    polylines = [segments[m][valid_points[m]].numpy() for m in torch.nonzero(maps).flatten().tolist()]
    kinds = [map_kind(int(cpu["map_type"][m])) for m in torch.nonzero(maps).flatten().tolist()]
    agents = cpu["agent_mask"].cpu().bool()
    history = _local_to_scene(cpu["agent_features"][..., :2], cpu["agent_pose"])[agents]  # [A', 11, 2]
    targets = cpu["target_mask"].cpu().bool()
    pose = gather_target_pose(batch["agent_pose"][b : b + 1], batch["target_index"][b : b + 1])[0].float().cpu()
    gt = target_to_scene(cpu["target_future"][None], pose[None])[0]  # [N, T, 2]
    modes = target_to_scene(out["trajectory"][b : b + 1].detach().float().cpu(), pose[None])[0]  # [N, 6, T, 2]
    return {"map_polylines": polylines, "map_kinds": kinds, "history": history.numpy(),
            "history_valid": cpu["agent_valid"].cpu().bool()[agents].numpy(),
            "gt_future": gt[targets].numpy(), "gt_valid": cpu["target_future_valid"].cpu().bool()[targets].numpy(),
            "modes": modes[targets].numpy(), "probability": out["score"][b].detach().float().cpu()[targets].numpy()}
