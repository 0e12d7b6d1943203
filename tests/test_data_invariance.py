"""Frame invariance on the real WOMD scenario: rotate + translate the whole Scenario proto, then
extract_scene + scene_to_sample must give the same local-frame features (to 1e-5)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from data_scene_factory import (
    assert_agent_features_close,
    assert_map_features_close,
    assert_target_future_close,
)

from data_prep.proto import scenario_pb2
from data_prep.scenario_features import extract_scene
from data_prep.scenarios import iter_scenarios
from flows.data.features import scene_to_sample


def _moved_scenario(scenario: scenario_pb2.Scenario, angle: float, shift: tuple[float, float, float]):
    """A copy with every global position, heading and velocity rotated about the z axis and shifted."""
    out = scenario_pb2.Scenario()
    out.CopyFrom(scenario)
    c, s = math.cos(angle), math.sin(angle)

    def move(p, xa: str, ya: str, za: str) -> None:
        x, y = getattr(p, xa), getattr(p, ya)
        setattr(p, xa, c * x - s * y + shift[0])
        setattr(p, ya, s * x + c * y + shift[1])
        setattr(p, za, getattr(p, za) + shift[2])

    for track in out.tracks:
        for st in track.states:
            if not st.valid:
                continue
            move(st, "center_x", "center_y", "center_z")
            st.heading = (st.heading + angle + math.pi) % (2 * math.pi) - math.pi
            vx, vy = st.velocity_x, st.velocity_y
            st.velocity_x, st.velocity_y = c * vx - s * vy, s * vx + c * vy
    for feature in out.map_features:
        kind = feature.WhichOneof("feature_data")
        body = getattr(feature, kind)
        if kind in ("lane", "road_line", "road_edge"):
            points = body.polyline
        elif kind == "stop_sign":
            points = [body.position]
        else:
            points = body.polygon
        for p in points:
            move(p, "x", "y", "z")
    for dyn in out.dynamic_map_states:
        for lane in dyn.lane_states:
            if lane.HasField("stop_point"):
                move(lane.stop_point, "x", "y", "z")
    return out


@pytest.fixture(scope="module")
def real_scenario(womd_sample_file) -> scenario_pb2.Scenario:
    (_, scenario), = list(iter_scenarios(womd_sample_file))
    return scenario


@pytest.mark.parametrize("angle,shift", [(1.1, (350.0, -1200.0, 4.0)), (-2.6, (-5000.0, 800.0, -30.0))])
def test_real_scenario_local_features_invariant(real_scenario, angle: float, shift) -> None:
    base = extract_scene(real_scenario, "val")
    moved = extract_scene(_moved_scenario(real_scenario, angle, shift), "val")
    # every agent, the map, and a truncated selection
    for max_agents, max_map in ((1000, 2000), (16, 128)):
        a = scene_to_sample(base, max_agents, max_map)
        b = scene_to_sample(moved, max_agents, max_map)
        for key in ("agent_valid", "map_point_valid", "agent_type", "map_type", "target_index", "target_ids"):
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
        assert a["map_features"].shape[0] == min(max_map, base["map_points"].shape[0])
        assert_agent_features_close(a, b)
        assert_map_features_close(a, b)
        assert_target_future_close(a, b)
        np.testing.assert_allclose(a["agent_pose"][:, :2], b["agent_pose"][:, :2], atol=1e-5)
        np.testing.assert_allclose(b["origin"][2], (a["origin"][2] + angle + math.pi) % (2 * math.pi) - math.pi,
                                   atol=1e-6)
    # features are not trivially zero: the real scene has moving targets and a map
    assert np.abs(a["target_future"]).max() > 5.0 and a["map_point_valid"].sum() > 500
