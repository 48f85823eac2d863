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


def test_stalled_counts_rollouts_that_stop_where_the_log_drives_on():
    """``stalled``: log replay never stalls; rollouts frozen at "now" stall wherever the log still drives at the end,
    and agents the log has slow at the end are left out of the figure."""
    import dataclasses

    import numpy as np

    arr = scenario_from_proto(generate_scenario(4321, "validation", 0)[0])
    replay = simulate_batch(LogReplayPolicy(), build_batch([arr], [0], include_future=True), num_rollouts=2,
                            signals=signal_schedule([arr]))[0]
    frozen = dataclasses.replace(replay, trajectory=np.repeat(replay.trajectory[:, :, :1], 80, axis=2))
    replay_rows, frozen_rows = agent_rows(arr, replay), agent_rows(arr, frozen)
    driving = [r for r in replay_rows if r.get("log_moving_at_end")]
    assert driving and len(driving) < len(replay_rows)  # both kinds of agents are in the test
    assert all(r["sim_stalled_fraction"] == 0.0 for r in driving)
    assert summarise(replay_rows)["all"]["stalled"] == 0.0
    assert all(r["sim_stalled_fraction"] == 1.0 for r in frozen_rows if r.get("log_moving_at_end"))
    assert all(r.get("sim_stalled_fraction") is None for r in frozen_rows if not r.get("log_moving_at_end"))
    assert summarise(frozen_rows)["all"]["stalled"] == 1.0


def test_markdown_table_rows_have_the_headers_column_count():
    """No header may contain a pipe (``|turn|`` once split the table's columns)."""
    from niva.wosac.diagnose import diagnose_markdown

    arr = scenario_from_proto(generate_scenario(4321, "validation", 0)[0])
    replay = simulate_batch(LogReplayPolicy(), build_batch([arr], [0], include_future=True), num_rollouts=2,
                            signals=signal_schedule([arr]))[0]
    doc = {"by_type": summarise(agent_rows(arr, replay)), "stationary_speed_m_s": 0.3, "stays_put_m": 0.5}
    table = [line for line in diagnose_markdown(doc).splitlines() if line.startswith("|")]
    assert len(table) >= 3
    assert len({line.count("|") for line in table}) == 1
