"""The per-type diagnosis (``niva.wosac.diagnose``) compares like with like: log replay, which copies the log's
invalid placeholder states as the official oracle does, must get exactly the log's own motion figures."""

from __future__ import annotations

import pytest

from niva.data.scenario import scenario_from_proto
from niva.data.synth import generate_scenario
from niva.sim.baselines import LogReplayPolicy
from niva.sim.batch import build_batch, signal_schedule
from niva.sim.runner import simulate_batch
from niva.wosac.diagnose import agent_rows, summarise


def test_log_replay_has_the_logs_own_speed_and_turning():
    rows = []
    vanished = 0
    for i in range(3):
        arr = scenario_from_proto(generate_scenario(4321, "validation", i)[0])
        traj = simulate_batch(LogReplayPolicy(), build_batch([arr], [i], include_future=True), num_rollouts=2,
                              signals=signal_schedule([arr]))[0]
        got = agent_rows(arr, traj)
        vanished += sum(r["log_future_steps"] < 80 for r in got)
        rows.extend(got)
    assert vanished > 0  # agents with invalid logged steps are in the test: their placeholders must not count
    s = summarise(rows)
    for kind, fig in s.items():
        assert fig["sim_mean_speed"] == pytest.approx(fig["log_mean_speed"], abs=1e-3), kind
        assert fig["sim_turn_abs"] == pytest.approx(fig["log_turn_abs"], abs=1e-3), kind
