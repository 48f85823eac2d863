"""ScenarioArrays from hand-built Scenario protos, field by field, and the masks against the official functions."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scenario_builder import full_scenario, history_only_scenario, make_track, minimal_scenario
from waymo_open_dataset.protos import scenario_pb2
from waymo_open_dataset.utils.sim_agents import submission_specs

from niva.data.scenario import (
    AgentType,
    MapType,
    ScenarioFormatError,
    SignalState,
    resample_polylines,
    scenario_from_proto,
)

SIM = submission_specs.ChallengeType.SIM_AGENTS
T = 91


@pytest.fixture(scope="module")
def arrays():
    return scenario_from_proto(full_scenario())


def test_scenario_level_fields(arrays):
    assert arrays.scenario_id == "a1b2c3d4e5f60001"
    assert arrays.current_time_index == 10 and arrays.sdc_index == 0
    assert arrays.timestamps.dtype == np.float64 and arrays.timestamps.shape == (T,)
    np.testing.assert_allclose(arrays.timestamps, np.arange(T) * 0.1, atol=1e-9)
    np.testing.assert_array_equal(arrays.objects_of_interest, [7, 11])
    assert arrays.num_steps == T and arrays.num_dynamic_map_states == T


def test_tracks_field_by_field(arrays):
    tr = arrays.tracks
    np.testing.assert_array_equal(tr.object_id, [7, 8, 9, 11, 12])
    assert tr.object_id.dtype == np.int64 and tr.object_type.dtype == np.int8
    np.testing.assert_array_equal(
        tr.object_type, [AgentType.VEHICLE, AgentType.PEDESTRIAN, AgentType.CYCLIST, AgentType.VEHICLE, AgentType.OTHER]
    )
    for name in ("x", "y", "z", "heading", "vx", "vy", "length", "width", "height"):
        a = getattr(tr, name)
        assert a.dtype == np.float32 and a.shape == (5, T), name
    t = np.arange(T)
    np.testing.assert_allclose(tr.x[0], 0.8 * t, rtol=1e-6, atol=1e-5)  # SDC: 8 m/s along +x
    np.testing.assert_allclose(tr.z[0], 0.5 + 0.01 * t, atol=1e-6)
    np.testing.assert_allclose(tr.vx[0], 8.0)
    np.testing.assert_allclose(tr.vy[0], 0.0)
    np.testing.assert_allclose(np.stack([tr.length[0], tr.width[0], tr.height[0]]),
                               np.broadcast_to([[4.5], [2.0], [1.6]], (3, T)), rtol=1e-6)
    ped_valid = np.delete(t, [3, 40])
    np.testing.assert_allclose(tr.heading[1, ped_valid], np.float32(math.pi / 2))
    np.testing.assert_allclose(tr.y[1, ped_valid], -1.0 + 0.12 * ped_valid, atol=1e-5)
    np.testing.assert_allclose(tr.vy[1, ped_valid], 1.2, atol=1e-6)
    # validity: invalid steps, late appearance, early disappearance
    assert tr.valid.dtype == bool
    assert tr.valid[0].all()
    np.testing.assert_array_equal(np.flatnonzero(~tr.valid[1]), [3, 40])
    np.testing.assert_array_equal(tr.valid[2], t >= 20)
    np.testing.assert_array_equal(tr.valid[3], t >= 5)
    np.testing.assert_array_equal(tr.valid[4], t <= 8)
    # raw placeholder values at invalid steps are kept, not cleaned or interpolated
    assert tr.length[1, 3] == -1.0 and tr.x[1, 3] == 0.0 and tr.length[2, 0] == -1.0


def test_masks(arrays):
    np.testing.assert_array_equal(arrays.is_sim_agent, [True, True, False, True, False])
    np.testing.assert_array_equal(arrays.is_eval_agent, [True, True, False, True, False])
    np.testing.assert_array_equal(arrays.sim_agent_ids, [7, 8, 11])


def _random_scenario(rng: np.random.Generator, num_steps: int) -> scenario_pb2.Scenario:
    sc = scenario_pb2.Scenario(scenario_id=f"r{rng.integers(1e9)}", current_time_index=10)
    n = int(rng.integers(1, 12))
    ids = rng.choice(10_000, size=n, replace=False)
    for i in range(n):
        valid = np.flatnonzero(rng.random(num_steps) < rng.choice([0.2, 0.8, 1.0]))
        sc.tracks.append(make_track(int(ids[i]), int(rng.integers(0, 5)), num_steps, valid, 1.0 * i, 0.0))
    sc.sdc_track_index = int(rng.integers(n))
    for k in rng.choice(n, size=int(rng.integers(0, n + 1)), replace=True):  # may repeat, may include the SDC
        sc.tracks_to_predict.add(track_index=int(k))
    return sc


@pytest.mark.parametrize("num_steps", [91, 11])
def test_masks_equal_official_functions(num_steps):
    rng = np.random.default_rng(num_steps)
    for _ in range(25):
        sc = _random_scenario(rng, num_steps)
        arr = scenario_from_proto(sc)
        assert list(arr.sim_agent_ids) == list(submission_specs.get_sim_agent_ids(sc, SIM))
        assert sorted(arr.eval_agent_ids) == list(submission_specs.get_evaluation_sim_agent_ids(sc, SIM))


def test_map_field_by_field(arrays):
    m = arrays.map
    np.testing.assert_array_equal(m.feature_id, np.arange(100, 110))
    np.testing.assert_array_equal(m.feature_type, [1, 1, 1, 2, 3, 4, 5, 6, 7, 0])
    assert m.feature_type[5] == MapType.STOP_SIGN and m.feature_type[9] == MapType.UNSET
    # lane types SURFACE_STREET, FREEWAY, BIKE_LANE; road line SOLID_DOUBLE_YELLOW; edge BOUNDARY
    np.testing.assert_array_equal(m.feature_subtype, [2, 1, 3, 7, 1, 0, 0, 0, 0, 0])
    np.testing.assert_array_equal(np.diff(m.start), [3, 2, 2, 2, 2, 1, 4, 3, 4, 0])
    assert m.start[0] == 0 and m.start[-1] == len(m.points) and m.points.dtype == np.float32
    np.testing.assert_array_equal(m.polyline(0), [[0, 0, 0], [10, 0, 0], [20, 0, 1]])
    np.testing.assert_array_equal(m.polyline(5), [[19.0, -1.5, 0.0]])  # the stop sign is its position
    np.testing.assert_array_equal(m.polyline(6)[[0, -1]], [[12, -2, 0], [12, 5, 0]])  # polygon not closed
    assert m.polyline(9).shape == (0, 3)
    np.testing.assert_array_equal(m.speed_limit_mph, [25, 0, 0, 0, 0, 0, 0, 0, 0, 0])
    np.testing.assert_array_equal(np.flatnonzero(m.interpolating), [1])
    np.testing.assert_array_equal(m.is_polygon(), [False] * 6 + [True] * 3 + [False])
    assert list(m.exit_lanes.row(0)) == [101] and list(m.entry_lanes.row(1)) == [100]
    assert list(m.left_neighbors.row(0)) == [102] and list(m.right_neighbors.row(2)) == [100, 101]
    assert list(m.stop_sign_lanes.row(5)) == [100, 102]
    for links, nonempty in ((m.entry_lanes, 1), (m.exit_lanes, 0), (m.left_neighbors, 0), (m.right_neighbors, 2),
                            (m.stop_sign_lanes, 5)):
        assert len(links) == 10 and np.flatnonzero(links.lengths()).tolist() == [nonempty]
    assert m.counts_by_type() == {"unset": 1, "lane": 3, "road_line": 1, "road_edge": 1, "stop_sign": 1,
                                  "crosswalk": 1, "speed_bump": 1, "driveway": 1}
    assert m.bounds() == (-5.0, -6.0, 25.0, 7.5)


def test_signals_union_over_steps(arrays):
    s = arrays.signals
    np.testing.assert_array_equal(s.lane_id, [100, 101])
    assert s.state.dtype == np.int8 and s.state.shape == (T, 2)
    assert (s.state[:50, 0] == SignalState.GO).all() and (s.state[50:, 0] == SignalState.STOP).all()
    assert (s.state[:30, 1] == SignalState.UNKNOWN).all() and (s.state[30:, 1] == SignalState.CAUTION).all()
    np.testing.assert_array_equal(s.stop_point, np.array([[19.5, 0, 1], [20, 0.5, 1]], np.float32))


def test_history_only_scenario_has_11_steps():
    arr = scenario_from_proto(history_only_scenario())
    assert arr.num_steps == 11 and arr.tracks.x.shape == (5, 11) and arr.signals.state.shape == (11, 2)
    np.testing.assert_array_equal(arr.is_sim_agent, [True, True, False, True, False])
    assert arr.tracks.valid[:, 10].tolist() == [True, True, False, True, False]


def test_missing_and_short_dynamic_map_states():
    sc = minimal_scenario("m", num_steps=91)
    arr = scenario_from_proto(sc)
    assert arr.signals.state.shape == (91, 0) and arr.signals.lane_id.shape == (0,)
    assert arr.num_dynamic_map_states == 0
    for _ in range(5):
        sc.dynamic_map_states.add().lane_states.add(lane=1, state=6)
    arr = scenario_from_proto(sc)
    assert arr.num_dynamic_map_states == 5 and arr.signals.state.shape == (91, 1)
    assert (arr.signals.state[:5, 0] == 6).all() and (arr.signals.state[5:, 0] == 0).all()
    assert np.isnan(arr.signals.stop_point).all()  # never given


def test_inconsistent_protos_name_scenario_and_field():
    sc = minimal_scenario("bad1")
    del sc.tracks[1].states[-1]
    with pytest.raises(ScenarioFormatError, match=r"'bad1'.*tracks\[1\]\.states"):
        scenario_from_proto(sc)
    sc = minimal_scenario("bad2", num_steps=11)
    for _ in range(12):
        sc.dynamic_map_states.add()
    with pytest.raises(ScenarioFormatError, match="dynamic_map_states"):
        scenario_from_proto(sc)
    sc = minimal_scenario("bad3")
    sc.tracks_to_predict.add(track_index=5)
    with pytest.raises(ScenarioFormatError, match=r"tracks_to_predict\[0\]"):
        scenario_from_proto(sc)


def test_resample_polylines(arrays):
    m = arrays.map
    before = m.points.copy()
    r = resample_polylines(m, 1.0)
    np.testing.assert_array_equal(m.points, before)  # pure
    assert r.spacing == 1.0 and m.spacing == 0.0
    for name in ("feature_id", "feature_type", "feature_subtype", "speed_limit_mph", "interpolating"):
        np.testing.assert_array_equal(getattr(r, name), getattr(m, name))
    lane = r.polyline(0)  # 20 m: 21 points 1 m apart, ends kept, z interpolated
    assert len(lane) == 21
    np.testing.assert_allclose(lane[:, 0], np.arange(21), atol=1e-5)
    np.testing.assert_allclose(lane[15], [15, 0, 0.5], atol=1e-5)
    np.testing.assert_allclose(resample_polylines(m, 2.0).polyline(1)[:, 1], [0, 2, 4, 6, 7.5], atol=1e-5)
    ring = r.polyline(6)  # crosswalk perimeter 18 m -> 18 points, the first not repeated, vertices kept
    assert len(ring) == 18 and not np.allclose(ring[0], ring[-1])
    for v in m.polyline(6):
        assert np.isclose(np.linalg.norm(ring - v, axis=1), 0, atol=1e-5).any()
    np.testing.assert_array_equal(r.polyline(5), m.polyline(5))
    assert len(r.polyline(9)) == 0
    for f in range(r.num_features):
        gaps = np.linalg.norm(np.diff(r.polyline(f)[:, :2], axis=0), axis=1)
        assert (gaps <= 1.0 + 1e-4).all(), f
    assert resample_polylines(m, 0) is m
