"""The scene drawer: one panel per target, in metres around it (x along its heading), every part labelled.

A panel shows the map by type, every agent's box and history, the target's predicted modes in the
target's colour with line width and opacity from their probability and `rank probability` at each
endpoint, and the ground truth dashed on top (drawn last); its title names the scene, the target
and its minADE / minFDE. `flows plot`, the validation-plots callback and `flows report` all draw
with `scene_figure`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from flows.plotting.style import GT_COLOUR, MAP_GROUPS, OTHER_AGENT_COLOUR, map_group, target_colour
from flows.plotting.view import TYPE_NAMES, SceneView, target_errors

MIN_HALF_SPAN = 15.0  # metres: a parked car's panel still shows its surroundings
MARGIN = 8.0
LABEL_SIZE = 6.5


def to_frame(xy: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Points [..., 2] into the frame of pose (x, y, heading): origin at (x, y), x axis along the heading."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    d = np.asarray(xy, dtype=np.float64) - pose[:2]
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def box_corners(box: np.ndarray) -> np.ndarray:
    """(x, y, heading, length, width) -> the 4 corners [4, 2]."""
    x, y, h, length, width = box
    c, s = np.cos(h), np.sin(h)
    local = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * [max(length, 0.5) / 2, max(width, 0.5) / 2]
    return np.stack([x + c * local[:, 0] - s * local[:, 1], y + s * local[:, 0] + c * local[:, 1]], axis=-1)


def _extent(view: SceneView, n: int, pose: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre and half side of a square view holding the target's history, ground truth and modes."""
    parts = [to_frame(view.history[view.target_agent[n]][view.history_valid[view.target_agent[n]]], pose),
             to_frame(view.gt_future[n][view.gt_valid[n]], pose), np.zeros((1, 2))]
    if view.modes is not None:
        parts.append(to_frame(view.modes[n].reshape(-1, 2), pose))
    pts = np.concatenate([p.reshape(-1, 2) for p in parts])
    lo, hi = pts.min(0), pts.max(0)
    return (lo + hi) / 2, max(float((hi - lo).max()) / 2 + MARGIN, MIN_HALF_SPAN)


def _draw_map(ax: Any, view: SceneView, pose: np.ndarray, centre: np.ndarray, half: float) -> set[str]:
    from matplotlib.collections import LineCollection, PolyCollection

    # one collection per map group, not an artist per polyline: a real scene has hundreds in view, and
    # matplotlib's cost is per artist (creating, laying out and drawing them)
    lines: dict[str, list[np.ndarray]] = {}
    fills: dict[str, list[np.ndarray]] = {}
    stops: list[np.ndarray] = []
    reach = half * 1.5
    for poly, code in zip(view.map_polylines, view.map_types.tolist(), strict=True):
        if len(poly) == 0:
            continue
        pts = to_frame(poly, pose)
        if not (np.abs(pts - centre) <= reach).all(axis=1).any():
            continue  # nothing of it in view
        group = map_group(int(code))
        if group == "stop_sign":
            stops.append(pts)
            continue
        if MAP_GROUPS[group]["fill"] is not None and len(pts) >= 3:
            fills.setdefault(group, []).append(pts)
        lines.setdefault(group, []).append(pts)
    for group, polygons in fills.items():
        style = MAP_GROUPS[group]
        ax.add_collection(PolyCollection(polygons, facecolors=style["color"], alpha=style["fill"], linewidths=0,
                                         zorder=1), autolim=False)
    for group, polylines in lines.items():
        style = MAP_GROUPS[group]
        ax.add_collection(LineCollection(polylines, colors=style["color"], linewidths=style["lw"],
                                         linestyles=[style["ls"]], zorder=1.5), autolim=False)
    if stops:
        pts = np.concatenate(stops)
        ax.scatter(pts[:, 0], pts[:, 1], marker="8", s=28, color=MAP_GROUPS["stop_sign"]["color"], zorder=2)
    return set(lines) | ({"stop_sign"} if stops else set())  # a filled group's outlines are in `lines` too


def _draw_agents(ax: Any, view: SceneView, n: int, pose: np.ndarray) -> None:
    from matplotlib.collections import LineCollection, PolyCollection

    colour_of = {int(a): target_colour(i) for i, a in enumerate(view.target_agent.tolist())}
    focal = int(view.target_agent[n])
    histories, history_colours, boxes, box_colours, box_widths = [], [], [], [], []
    for a in range(len(view.agent_box)):
        if not view.agent_box_valid[a]:
            continue
        colour = colour_of.get(a, OTHER_AGENT_COLOUR)
        hist = to_frame(view.history[a][view.history_valid[a]], pose)
        corners = to_frame(box_corners(view.agent_box[a]), pose)
        if a == focal:
            if len(hist) > 1:
                ax.plot(hist[:, 0], hist[:, 1], color=colour, lw=1.8, zorder=4, solid_capstyle="round")
            ax.fill(corners[:, 0], corners[:, 1], facecolor=colour, edgecolor=colour, lw=1.4, alpha=0.9, zorder=7)
            continue
        if len(hist) > 1:
            histories.append(hist)
            history_colours.append(colour)
        boxes.append(corners)
        box_colours.append(colour)
        box_widths.append(1.4 if a in colour_of else 0.7)
    # the other agents as two collections (one artist each, not two per agent)
    if histories:
        ax.add_collection(LineCollection(histories, colors=history_colours, linewidths=0.8, alpha=0.7, zorder=3,
                                         capstyle="round"), autolim=False)
    if boxes:
        ax.add_collection(PolyCollection(boxes, facecolors="white", edgecolors=box_colours, linewidths=box_widths,
                                         zorder=3.5), autolim=False)


def _place_labels(ax: Any, anchors: list[tuple[np.ndarray, str, str]], half: float) -> None:
    """Rank/probability labels beside their endpoints, moved apart vertically so none overlap."""
    from matplotlib.collections import LineCollection

    # a panel's axes are about 3.5 inches (250 pt) for 2 * half metres: a 6.5-pt label with its padding
    # is some 10 pt high and 30 pt wide; these spacings leave a little air around that
    step = half * 0.1
    width = half * 0.3
    placed: list[np.ndarray] = []
    leaders: list[np.ndarray] = []
    leader_colours: list[str] = []
    for xy, text, colour in anchors:
        for k in range(16):
            dy = step * ((k + 1) // 2) * (1 if k % 2 else -1)
            pos = xy + np.array([step * 0.6, dy])
            if all(abs(pos[0] - q[0]) >= width or abs(pos[1] - q[1]) >= step * 0.999 for q in placed):
                break
        placed.append(pos)
        if k:  # moved off its endpoint: a leader line to it
            leaders.append(np.stack([xy, pos]))
            leader_colours.append(colour)
        ax.text(pos[0], pos[1], text, fontsize=LABEL_SIZE, color=colour, zorder=8, va="center",
                bbox={"boxstyle": "round,pad=0.15", "fc": "white", "ec": "none", "alpha": 0.8})
    if leaders:
        # plain segments under the labels' boxes, one artist: annotation arrows clipped to each box cost
        # a tenth of a gallery's drawing time
        ax.add_collection(LineCollection(leaders, colors=leader_colours, linewidths=0.5, alpha=0.6, zorder=7.9,
                                         clip_on=False), autolim=False)  # to labels beyond the axes too


def draw_target(ax: Any, view: SceneView, n: int) -> set[str]:
    """Panel of target `n` of `view` on matplotlib axes; returns the map groups it drew (for the legend)."""
    pose = view.target_pose(n)
    colour = target_colour(n)
    centre, half = _extent(view, n, pose)
    used = _draw_map(ax, view, pose, centre, half)
    _draw_agents(ax, view, n, pose)
    anchors = []
    if view.modes is not None:
        prob = view.probability[n] if view.probability is not None else np.full(view.modes.shape[1], 1 / view.modes.shape[1])
        top = max(float(prob.max()), 1e-9)
        order = np.argsort(-prob, kind="stable")
        for rank, k in reversed(list(enumerate(order.tolist(), start=1))):  # most probable drawn last, on top
            pts = to_frame(view.modes[n, k], pose)
            p = float(prob[k])
            ax.plot(pts[:, 0], pts[:, 1], color=colour, lw=0.6 + 3.0 * p, alpha=0.25 + 0.75 * p / top, zorder=5 + p,
                    solid_capstyle="round")
            ax.scatter(pts[-1:, 0], pts[-1:, 1], s=8 + 30 * p, color=colour, alpha=0.35 + 0.65 * p / top, zorder=6)
            anchors.append((pts[-1], f"{rank}: {p:.2f}", colour))
        _place_labels(ax, anchors[::-1], half)  # rank 1 placed first, nearest its endpoint
    gt = to_frame(view.gt_future[n], pose)
    valid = view.gt_valid[n]
    if valid.any():
        # ground truth dashed and on top; invalid steps break the line instead of joining across them
        line = np.where(valid[:, None], gt, np.nan)
        ax.plot(line[:, 0], line[:, 1], color=GT_COLOUR, lw=1.6, ls=(0, (3, 2)), zorder=9)
        end = gt[np.nonzero(valid)[0][-1]]
        ax.scatter([end[0]], [end[1]], marker="X", s=36, color=GT_COLOUR, zorder=9.5)
    ade, fde = target_errors(view)
    kind = TYPE_NAMES.get(int(view.agent_type[view.target_agent[n]]), "?")
    if view.modes is None:
        errors = "ground truth (no predictions)"
    else:
        errors = f"minADE {ade[n]:.2f} m   minFDE {fde[n]:.2f} m" if np.isfinite(ade[n]) else "no valid ground truth"
    ax.set_title(f"{view.scenario_id[:16]}  target {view.target_ids[n]} ({kind.lower()})\n{errors}", fontsize=8,
                 color=colour)
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_aspect("equal")
    ax.set_xlabel("x along the target's heading [m]", fontsize=7)
    ax.set_ylabel("y, left of the target [m]", fontsize=7)
    ax.tick_params(labelsize=6)
    ax.grid(alpha=0.15, lw=0.5)
    return used


def legend_handles(groups: set[str], with_modes: bool) -> list[Any]:
    """Legend entries: ground truth, modes, target / other agents, and the map groups drawn."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    handles = [Line2D([], [], color=GT_COLOUR, lw=1.6, ls=(0, (3, 2)), marker="X", ms=5, label="ground truth")]
    if with_modes:
        handles += [Line2D([], [], color=target_colour(0), lw=3.0, label="likely mode (rank: probability)"),
                    Line2D([], [], color=target_colour(0), lw=0.9, alpha=0.35, label="unlikely mode")]
    handles += [Patch(facecolor=target_colour(0), edgecolor=target_colour(0), label="target box, history"),
                Patch(facecolor="white", edgecolor=OTHER_AGENT_COLOUR, label="other agents")]
    for group in MAP_GROUPS:
        if group in groups:
            s = MAP_GROUPS[group]
            if group == "stop_sign":
                handles.append(Line2D([], [], color=s["color"], marker="8", lw=0, label=s["label"]))
            elif s["fill"] is not None:
                handles.append(Patch(facecolor=s["color"], alpha=max(s["fill"], 0.3), label=s["label"]))
            else:
                handles.append(Line2D([], [], color=s["color"], lw=max(s["lw"], 0.9), ls=s["ls"], label=s["label"]))
    return handles


def target_panels(views: Sequence[SceneView], max_panels: int | None = None) -> list[tuple[SceneView, int]]:
    """(view, target) of every target of `views`, in order, at most `max_panels`."""
    panels = [(v, n) for v in views for n in range(v.num_targets)]
    return panels[:max_panels] if max_panels is not None else panels


def scene_figure(panels: Sequence[tuple[SceneView, int]], columns: int = 3, title: str | None = None,
                 panel_inches: float = 4.6):
    """A pyplot-free Figure with one panel per (view, target) and one legend below them."""
    from matplotlib.figure import Figure

    if not panels:
        raise ValueError("scene_figure: no targets to draw")
    cols = min(columns, len(panels))
    rows = -(-len(panels) // cols)
    fig = Figure(figsize=(panel_inches * cols, panel_inches * rows + 0.9), dpi=110, layout="constrained")
    fig.get_layout_engine().set(h_pad=0.12, hspace=0.06)  # a panel's title clear of the x label above it
    axes = fig.subplots(rows, cols, squeeze=False).flatten()
    groups: set[str] = set()
    for ax, (view, n) in zip(axes, panels, strict=False):
        groups |= draw_target(ax, view, n)
    for ax in axes[len(panels):]:
        ax.axis("off")
    with_modes = any(v.modes is not None for v, _ in panels)
    fig.legend(handles=legend_handles(groups, with_modes), loc="outside lower center", ncol=min(6, 3 + len(groups)),
               fontsize=7, frameon=False)
    if title:
        fig.suptitle(title, fontsize=9)
    return fig
