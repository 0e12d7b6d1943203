"""Two-phase signal plan of a signalised intersection: green, yellow, all-red per road, cycling."""

from __future__ import annotations

import numpy as np

from data_prep.proto import map_pb2

State = map_pb2.TrafficSignalLaneState.State
GO, CAUTION, STOP = State.LANE_STATE_GO, State.LANE_STATE_CAUTION, State.LANE_STATE_STOP

YELLOW_S = 3.0
ALL_RED_S = 1.0


def signal_plan(rng: np.random.Generator, num_steps: int, start_step: int, dt: float = 0.1) -> np.ndarray:
    """States of the two roads' signals at steps start_step .. start_step + num_steps - 1: [num_steps, 2]."""
    green = rng.uniform(6.0, 16.0, size=2)
    # one cycle: road 0 green, yellow, all red, then road 1 green, yellow, all red
    durations = np.array([green[0], YELLOW_S, ALL_RED_S, green[1], YELLOW_S, ALL_RED_S])
    states = np.array([[GO, STOP], [CAUTION, STOP], [STOP, STOP], [STOP, GO], [STOP, CAUTION], [STOP, STOP]])
    bounds = np.cumsum(durations)
    cycle = bounds[-1]
    offset = rng.uniform(0.0, cycle)
    t = (np.arange(start_step, start_step + num_steps) * dt + offset) % cycle
    phase = np.searchsorted(bounds, t, side="right")
    return states[np.minimum(phase, 5)].astype(np.int64)
