"""How each map type and each part of a scene looks (one place, so every figure reads the same)."""

from __future__ import annotations

from data_prep.womd import CROSSWALK, DRIVEWAY, ROAD_EDGE_BASE, ROAD_LINE_BASE, SPEED_BUMP, STOP_SIGN

# Per map-type group: how it is drawn and its legend label. Lanes by LaneType; road lines white
# or yellow, broken ones dashed (RoadLineType 1 and 4, 5 are broken; 4..8 are yellow).
MAP_GROUPS = {
    "lane": {"label": "lane centre", "color": "0.72", "lw": 0.8, "ls": (0, (4, 3)), "fill": None},
    "freeway": {"label": "freeway lane", "color": "#8fa3bf", "lw": 0.9, "ls": (0, (4, 3)), "fill": None},
    "bike_lane": {"label": "bike lane", "color": "#7fbf7f", "lw": 0.9, "ls": (0, (1, 2)), "fill": None},
    "white_line": {"label": "white road line", "color": "0.55", "lw": 0.7, "ls": "-", "fill": None},
    "white_broken": {"label": "white broken line", "color": "0.55", "lw": 0.7, "ls": (0, (6, 4)), "fill": None},
    "yellow_line": {"label": "yellow road line", "color": "#d4a017", "lw": 0.8, "ls": "-", "fill": None},
    "yellow_broken": {"label": "yellow broken line", "color": "#d4a017", "lw": 0.8, "ls": (0, (6, 4)), "fill": None},
    "road_edge": {"label": "road edge", "color": "0.2", "lw": 1.3, "ls": "-", "fill": None},
    "crosswalk": {"label": "crosswalk", "color": "#b5a642", "lw": 0.6, "ls": "-", "fill": 0.22},
    "speed_bump": {"label": "speed bump", "color": "#e08a3c", "lw": 0.6, "ls": "-", "fill": 0.3},
    "driveway": {"label": "driveway", "color": "0.6", "lw": 0.5, "ls": "-", "fill": 0.12},
    "stop_sign": {"label": "stop sign", "color": "#c0392b", "lw": 0.0, "ls": "-", "fill": None},
}

# Colour of each target's mode set (and its box and history): distinct, dark enough on white.
TARGET_COLOURS = ("#1f77b4", "#d62728", "#9467bd", "#ff7f0e", "#17becf", "#8c564b", "#e377c2", "#2ca02c")
GT_COLOUR = "black"
OTHER_AGENT_COLOUR = "0.55"


def map_group(code: int) -> str:
    """The MAP_GROUPS key of a map type code (docs/contracts.md section 1)."""
    if code == 1:
        return "freeway"
    if code == 3:
        return "bike_lane"
    if code < ROAD_LINE_BASE:
        return "lane"
    if code < ROAD_EDGE_BASE:
        line = code - ROAD_LINE_BASE  # RoadLineType
        yellow = 4 <= line <= 8
        broken = line in (1, 4, 5)
        return ("yellow" if yellow else "white") + ("_broken" if broken else "_line")
    if code < STOP_SIGN:
        return "road_edge"
    return {STOP_SIGN: "stop_sign", CROSSWALK: "crosswalk", SPEED_BUMP: "speed_bump", DRIVEWAY: "driveway"}.get(code, "lane")


def target_colour(n: int) -> str:
    """The colour of target `n` of a scene."""
    return TARGET_COLOURS[n % len(TARGET_COLOURS)]
