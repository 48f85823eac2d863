"""Behaviour of `generate_scenario`: deterministic, WOMD-valid, official specs find the agents, latents line up."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from synth_fixtures import TEMPLATES, TINY, tiny_scenario
from waymo_open_dataset.protos import scenario_pb2
from waymo_open_dataset.utils.sim_agents import submission_specs

from niva.data.scenario import scenario_from_proto
from niva.data.synth import generate_scenario
from niva.data.synth.agents import INTENTIONS
from niva.data.synth.assemble import truncate_to_history

CT = submission_specs.ChallengeType.SIM_AGENTS


def test_same_seed_same_bytes_and_other_index_differs():
    a, rows_a = tiny_scenario(3)
    b, rows_b = tiny_scenario(3)
    c, _ = tiny_scenario(4)
    assert a.SerializeToString(deterministic=True) == b.SerializeToString(deterministic=True)
    assert pd.DataFrame(rows_a).equals(pd.DataFrame(rows_b))
    assert a.scenario_id != c.scenario_id
    assert a.SerializeToString() != c.SerializeToString()


def test_split_changes_the_scenario():
    a, _ = generate_scenario(0, "training", 0, **TINY)
    b, _ = generate_scenario(0, "validation", 0, **TINY)
    assert a.scenario_id != b.scenario_id


@pytest.mark.parametrize("template", TEMPLATES)
def test_every_template_is_a_valid_womd_scenario(template):
    for index in range(2):
        sc, rows = tiny_scenario(index, template)
        sc = scenario_pb2.Scenario.FromString(sc.SerializeToString())  # round trip through bytes
        arrays = scenario_from_proto(sc)
        assert arrays.tracks.x.shape[1] == 91 and arrays.current_time_index == 10
        assert len(sc.timestamps_seconds) == 91 and len(sc.dynamic_map_states) == 91
        np.testing.assert_allclose(np.diff(sc.timestamps_seconds), 0.1, atol=1e-6)
        sim = set(submission_specs.get_sim_agent_ids(sc, CT))
        ev = set(submission_specs.get_evaluation_sim_agent_ids(sc, CT))
        assert sim and ev and ev <= sim, (template, index)
        sdc = sc.tracks[sc.sdc_track_index]
        assert sdc.object_type == scenario_pb2.Track.TYPE_VEHICLE and all(s.valid for s in sdc.states)
        assert 1 <= len(sc.tracks_to_predict) <= 8
        assert sc.sdc_track_index not in {t.track_index for t in sc.tracks_to_predict}
        kinds = {f.WhichOneof("feature_data") for f in sc.map_features}
        assert {"lane", "road_edge"} <= kinds
        ids = [f.id for f in sc.map_features]
        assert len(ids) == len(set(ids))
        # lane centres at about 0.5 m, road edges at about 1 m (cost of the official road-edge feature)
        lane = next(f.lane for f in sc.map_features if f.HasField("lane") and not f.lane.interpolating)
        p = np.array([[q.x, q.y] for q in lane.polyline])
        assert np.median(np.linalg.norm(np.diff(p, axis=0), axis=1)) == pytest.approx(0.5, abs=0.06)
        # the scene stays compact: 150-250 m across at most
        x0, y0, x1, y1 = arrays.map.bounds()[:4]
        assert max(x1 - x0, y1 - y0) < 260
        # latent rows: one per track, same ids, known intentions
        assert sorted(r["object_id"] for r in rows) == sorted(t.id for t in sc.tracks)
        assert all(r["intention"] in INTENTIONS for r in rows)
        assert all(np.isfinite(r["style"]) for r in rows)


def test_default_options_give_8_to_64_agents_with_all_types():
    types, counts = set(), []
    for index in range(4):
        sc, _ = generate_scenario(1, "validation", index)
        counts.append(len(sc.tracks))
        types |= {t.object_type for t in sc.tracks}
    assert all(8 <= c <= 64 for c in counts), counts
    assert {1, 2} <= types


def test_signalised_junction_has_stop_points_and_no_two_conflicting_greens():
    from niva.data.synth.generate import build_network, scenario_rng
    from niva.data.synth.signals import ARROW_GO, GO

    net = build_network(scenario_rng(5, "validation", 0), "four_way")
    sig = net.signals
    assert sig is not None and net.signal_lanes
    for t in np.arange(0, sig.cycle, 0.5):
        st = sig.states_at(float(t))
        go = [lid for lid, s in st.items() if s in (GO, ARROW_GO)]
        for a in go:
            for b in go:
                if b in net.conflicts[a]:
                    # only permissive pairs (a left turn yielding to oncoming traffic) may share a green
                    assert net.lanes[a].priority != net.lanes[b].priority, (t, a, b)
    sc, _ = generate_scenario(5, "validation", 0, template="four_way", num_agents=10)
    states = sc.dynamic_map_states[10].lane_states
    assert len(states) == len(net.signal_lanes)
    assert all(s.HasField("stop_point") and s.state != 0 for s in states)


def test_t_junction_stop_signs_reference_real_lanes():
    sc, _ = tiny_scenario(0, "t_junction")
    lanes = {f.id for f in sc.map_features if f.HasField("lane")}
    signs = [f.stop_sign for f in sc.map_features if f.HasField("stop_sign")]
    assert signs and all(set(s.lane) <= lanes and len(s.lane) for s in signs)


def test_test_split_view_keeps_history_only():
    sc, _ = tiny_scenario(1)
    hist = truncate_to_history(sc)
    assert len(hist.timestamps_seconds) == 11 and len(hist.dynamic_map_states) == 11
    assert all(len(t.states) == 11 for t in hist.tracks)
    assert [t.id for t in hist.tracks] == [t.id for t in sc.tracks]
    assert list(hist.tracks_to_predict) == list(sc.tracks_to_predict)
    assert submission_specs.get_sim_agent_ids(hist, CT) == submission_specs.get_sim_agent_ids(sc, CT)
    assert scenario_from_proto(hist).tracks.x.shape[1] == 11
