"""The ``womd`` synthetic profile: WOMD-sized scenes (50-80 sim agents, ~200 lane segments) with a consistent map."""

from __future__ import annotations

import numpy as np
import pytest

from niva.data.scenario import scenario_from_proto, validate_scenario
from niva.data.synth import generate_scenario
from niva.data.synth.writer import PROFILES

WOMD = PROFILES["womd"]["options"]


@pytest.mark.parametrize("template", ["four_way", "t_junction", "multilane", "merge"])
def test_womd_profile_scenes_are_womd_sized_and_their_lane_graph_is_consistent(template):
    scenario, _ = generate_scenario(0, "validation", 1, template=template, **WOMD)
    arrays = scenario_from_proto(scenario)
    validate_scenario(arrays, require_sim_agents=True)
    assert int(arrays.is_sim_agent.sum()) >= 35
    lanes = {f.id: f.lane for f in scenario.map_features if f.HasField("lane")}
    assert len(lanes) >= 60
    ids = [f.id for f in scenario.map_features]
    assert len(ids) == len(set(ids))
    for fid, lane in lanes.items():
        pts = np.array([(p.x, p.y) for p in lane.polyline])
        assert len(pts) >= 2
        for other in lane.exit_lanes:
            assert other in lanes and fid in lanes[other].entry_lanes
            if not lane.interpolating and not lanes[other].interpolating:  # consecutive segments share an end point
                start = lanes[other].polyline[0]
                assert np.hypot(pts[-1, 0] - start.x, pts[-1, 1] - start.y) < 1.0
        for other in lane.entry_lanes:
            assert other in lanes and fid in lanes[other].exit_lanes
        for nb in (*lane.left_neighbors, *lane.right_neighbors):
            assert nb.feature_id in lanes
            assert 0 <= nb.self_start_index <= nb.self_end_index < len(lane.polyline)
            assert 0 <= nb.neighbor_start_index <= nb.neighbor_end_index < len(lanes[nb.feature_id].polyline)
    for f in scenario.map_features:
        if f.HasField("stop_sign"):
            assert all(lid in lanes for lid in f.stop_sign.lane)
    for state in scenario.dynamic_map_states:
        assert all(ls.lane in lanes for ls in state.lane_states)


def test_womd_profile_options_leave_the_default_scenes_alone():
    """map_scale=1 and no segmenting: exactly the default generator's bytes."""
    a, _ = generate_scenario(3, "validation", 2)
    b, _ = generate_scenario(3, "validation", 2, map_scale=1.0, lane_segment_m=None)
    assert a.SerializeToString(deterministic=True) == b.SerializeToString(deterministic=True)
    c, _ = generate_scenario(3, "validation", 2, lane_segment_m=8.0)
    n_lanes = [sum(f.HasField("lane") for f in s.map_features) for s in (a, c)]
    assert n_lanes[1] > n_lanes[0]
