"""The WOMD motion-challenge metric configuration (`GetChallengeConfig` of the official code)."""

from __future__ import annotations

import math

# WOMD Track.ObjectType codes of the reported breakdowns, in the official output order.
from data_prep.womd import CURRENT_INDEX, FUTURE_STEPS, OBJECT_TYPE_CODES, OBJECT_TYPE_NAMES, STEPS_PER_SECOND  # noqa: F401

TRACK_STEPS_PER_SECOND = STEPS_PER_SECOND
PREDICTION_STEPS_PER_SECOND = 2
CURRENT_STEP = CURRENT_INDEX  # track_history_samples
NUM_FUTURE_STEPS = FUTURE_STEPS
NUM_PREDICTION_POINTS = 16
# Track steps between two 2 Hz prediction points (10 Hz / 2 Hz).
STEPS_PER_POINT = TRACK_STEPS_PER_SECOND // PREDICTION_STEPS_PER_SECOND
MAX_PREDICTIONS = 6

SPEED_LOWER_BOUND = 1.4
SPEED_UPPER_BOUND = 11.0
SPEED_SCALE_LOWER = 0.5
SPEED_SCALE_UPPER = 1.0

# measurement_step (2 Hz index), horizon name, lateral and longitudinal miss thresholds (m).
MEASUREMENT_STEPS = (5, 9, 15)
HORIZON_NAMES = ("3s", "5s", "8s")
LATERAL_MISS_THRESHOLDS = (1.0, 1.8, 3.0)
LONGITUDINAL_MISS_THRESHOLDS = (2.0, 3.6, 6.0)


# Trajectory types of ClassifyTrack (metrics/motion_metrics_utils.h).
TRAJECTORY_TYPE_NAMES = (
    "STATIONARY",
    "STRAIGHT",
    "STRAIGHT_LEFT",
    "STRAIGHT_RIGHT",
    "LEFT_U_TURN",
    "LEFT_TURN",
    "RIGHT_U_TURN",
    "RIGHT_TURN",
)
NUM_TRAJECTORY_TYPES = len(TRAJECTORY_TYPE_NAMES)
STATIONARY, STRAIGHT, STRAIGHT_LEFT, STRAIGHT_RIGHT = 0, 1, 2, 3
LEFT_U_TURN, LEFT_TURN, RIGHT_U_TURN, RIGHT_TURN = 4, 5, 6, 7

# ClassifyTrack thresholds since March 2024 (commit 62b97ad).
STATIONARY_MAX_SPEED = 2.0
STATIONARY_MAX_DISPLACEMENT = 3.0
STRAIGHT_MAX_LATERAL = 2.5
STRAIGHT_MAX_ABS_HEADING_DIFF = math.pi / 6.0
U_TURN_MAX_LONGITUDINAL = 0.0


def breakdown_name(type_index: int, step_index: int) -> str:
    """Official breakdown name, e.g. `TYPE_VEHICLE_15`."""
    return f"TYPE_{OBJECT_TYPE_NAMES[type_index]}_{MEASUREMENT_STEPS[step_index]}"


def point_track_step(point: int) -> int:
    """Track step of 2 Hz prediction point `point` (PredictionToTrackStep)."""
    return (point + 1) * STEPS_PER_POINT + CURRENT_STEP
