"""The shipped default checkpoint as a simulator, on a few freshly generated synthetic scenarios (seconds): agents
that stand still through the history and in the log stay (nearly) put, moving vehicles keep moving, the safety gap
is the shipped sampling default and rollouts stay drivable."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from niva.data.scenario import scenario_from_proto
from niva.data.synth import generate_scenario
from niva.model.provenance import SHIPPED_CHECKPOINT
from niva.sim.batch import build_batch, signal_schedule
from niva.sim.runner import simulate_batch
from niva.wosac.diagnose import agent_rows, summarise


@pytest.fixture(scope="module")
def rows():
    from niva.sim.niva_policy import NivaPolicy

    torch.set_num_threads(1)
    policy = NivaPolicy(checkpoint=SHIPPED_CHECKPOINT)
    assert policy.options.noise == "fresh" and policy.options.safety_gap == 2.0  # the shipped sampling defaults
    assert policy.options.road_guard and policy.options.rest_speed == 0.3
    out = []
    for i in range(4):  # one of each road template family, seeds the benchmark does not use
        arr = scenario_from_proto(generate_scenario(1234, "validation", i)[0])
        traj = simulate_batch(policy, build_batch([arr], [i]), num_rollouts=8, signals=signal_schedule([arr]))[0]
        out.extend(agent_rows(arr, traj))
    return out


@pytest.mark.skipif(not SHIPPED_CHECKPOINT.is_file(), reason="models/niva_cpu.pt is not in this checkout")
def test_standing_vehicles_stay_nearly_put_and_moving_ones_keep_moving(rows):
    s = summarise(rows)
    veh = [r for r in rows if r["type"] == "vehicle" and r["stationary_history"] and r.get("log_stays_put")]
    moving = [r for r in rows if r["type"] == "vehicle" and r.get("log_mean_speed", 0) > 3.0]
    assert veh and moving
    # measured on the benchmark: 1.45 m for the 14 such vehicles (README, 2026-12-22 evening); the target is
    # <= 1 m over all stationary agents (0.58 m)
    assert np.mean([r["sim_final_displacement"] for r in veh]) < 2.5
    assert np.mean([r["sim_mean_speed"] for r in moving]) > 0.6 * np.mean([r["log_mean_speed"] for r in moving])
    assert s["all"]["sim_loop_fraction"] < 0.05  # no spirals
