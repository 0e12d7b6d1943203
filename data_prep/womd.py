"""WOMD constants (docs/contracts.md section 1): the 91-step timeline, object types, map type codes."""

from __future__ import annotations

STEPS_PER_SECOND = 10
NUM_STEPS = 91
CURRENT_INDEX = 10  # current_time_index of a Scenario
HISTORY_STEPS = CURRENT_INDEX + 1  # steps 0..10
FUTURE_STEPS = NUM_STEPS - HISTORY_STEPS  # steps 11..90

# Track.ObjectType codes of the predicted (and reported) types, and their names.
OBJECT_TYPE_CODES = (1, 2, 3)
OBJECT_TYPE_NAMES = ("VEHICLE", "PEDESTRIAN", "CYCLIST")

# Map segment type codes (`map_types`): lane = its LaneType, road line 5 + RoadLineType,
# road edge 14 + RoadEdgeType, then stop sign, crosswalk, speed bump, driveway.
ROAD_LINE_BASE = 5
ROAD_EDGE_BASE = 14
STOP_SIGN = 17
CROSSWALK = 18
SPEED_BUMP = 19
DRIVEWAY = 20
NUM_MAP_TYPES = 21
