"""``bench/ade_where.py``: a rollout's displacement from the log split along and across the logged heading, and the
gap_where stall reason "before a stop line" read from the logged signal states."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from bench_fixtures import load_bench


def _log_heading_north() -> torch.Tensor:
    """One agent driving north at 5 m/s for 91 steps: x, y, z, heading [91, 4]."""
    t = torch.arange(91, dtype=torch.float64)
    return torch.stack([torch.zeros_like(t), 0.5 * t, torch.zeros_like(t), torch.full_like(t, math.pi / 2)], -1)


def test_an_error_ahead_of_the_log_is_along_track_and_one_beside_it_cross_track():
    ade_where = load_bench("ade_where")
    log = _log_heading_north()
    ahead, beside = log.clone(), log.clone()
    ahead[11:, 1] += 2.0  # 2 m further up the road: too fast
    beside[11:, 0] += 1.0  # 1 m to the side: another lane
    xyzh = torch.stack([log, ahead, beside])[:, None]  # [1 + 2 rollouts, 1 agent, 91, 4]
    valid = torch.ones(1, 91, dtype=torch.bool)
    ade, along, cross = ade_where.errors(xyzh, valid)
    assert ade[:, 0].tolist() == pytest.approx([2.0, 1.0])
    assert along[:, 0].tolist() == pytest.approx([2.0, 0.0], abs=1e-9)
    assert cross[:, 0].tolist() == pytest.approx([0.0, 1.0], abs=1e-9)


def test_only_the_logs_valid_future_steps_count():
    ade_where = load_bench("ade_where")
    log = _log_heading_north()
    sim = log.clone()
    sim[11:51, 1] += 1.0
    sim[51:, 1] += 100.0  # where the log is invalid: not scored
    valid = torch.ones(1, 91, dtype=torch.bool)
    valid[0, 51:] = False
    ade, along, _ = ade_where.errors(torch.stack([log, sim])[:, None], valid)
    assert float(ade[0, 0]) == pytest.approx(1.0) and float(along[0, 0]) == pytest.approx(1.0)


def test_total_turn_is_the_wrapped_heading_change_over_the_future():
    ade_where = load_bench("ade_where")
    heading = torch.zeros(2, 91, dtype=torch.float64)
    heading[0, 10:] = torch.linspace(3.0, 3.0 + math.pi / 2, 81, dtype=torch.float64)  # a left turn across +-pi
    valid = torch.ones(2, 91, dtype=torch.bool)
    turn = ade_where.total_turn(heading, valid)
    assert turn.tolist() == pytest.approx([math.pi / 2, 0.0])


def test_along_rank_places_the_log_among_the_rollouts_end_positions():
    ade_where = load_bench("ade_where")
    log = _log_heading_north()  # 1 m per step northwards from the last history step
    rollouts = [log.clone() for _ in range(4)]
    for r, lag in enumerate((-3.0, -1.0, 2.0, 5.0)):  # end 3 m short, 1 m short, 2 m and 5 m beyond the log
        rollouts[r][11:, 1] += lag * torch.linspace(0, 1, 80, dtype=torch.float64)
    xyzh = torch.stack([log] + rollouts)[:, None]
    valid = torch.ones(1, 91, dtype=torch.bool)
    rank, offset, speed = ade_where.along_rank(xyzh, valid, 0)
    assert rank == pytest.approx(0.5) and offset == pytest.approx(0.5)  # median of (-3, -1, 2, 5)
    assert speed == pytest.approx(5.0)  # the log's speed over the last history step
    slow = torch.stack([log] + [x - torch.tensor([0.0, 10.0, 0.0, 0.0], dtype=torch.float64) for x in rollouts])
    slow[:, :11] = log[:11]
    assert ade_where.along_rank(slow[:, None], valid, 0)[0] == 1.0  # the log beyond every rollout
    valid[0, 60:] = False  # 49 valid future steps: still read at its last valid one
    assert ade_where.along_rank(xyzh, valid, 0) is not None
    valid[0, 40:] = False  # 29: too short
    assert ade_where.along_rank(xyzh, valid, 0) is None


def test_speed_at_reads_the_log_and_the_mean_rollout_speed_at_the_profile_steps():
    ade_where = load_bench("ade_where")
    log = _log_heading_north()  # 5 m/s
    slow = log.clone()
    slow[11:, 1] = log[10, 1] + 0.2 * torch.arange(1, 81, dtype=torch.float64)  # 2 m/s from "now" on
    xyzh = torch.stack([log, slow, log])[:, None]  # rollouts at 2 and 5 m/s: mean 3.5
    valid = torch.ones(1, 91, dtype=torch.bool)
    valid[0, 50] = False
    prof = ade_where.speed_at(xyzh, valid, 0)
    assert len(prof) == len(ade_where.PROFILE_STEPS)
    assert prof[0] == pytest.approx((5.0, 3.5))
    assert prof[2] is None  # step 50 (4 s) is not valid in the log
    assert prof[-1] == pytest.approx((5.0, 3.5))


def test_a_stalled_vehicle_is_put_down_to_the_stop_line_ahead_and_its_logged_light():
    from niva.data.scenario import TrafficSignals

    gap_where = load_bench("gap_where")
    state = np.full((91, 2), 6, dtype=np.int8)  # GO
    state[:50, 0] = 4  # lane 0 red until step 50
    signals = TrafficSignals(lane_id=np.array([1, 2]), state=state,
                             stop_point=np.array([[0.0, 10.0, 0.0], [50.0, 50.0, 0.0]], dtype=np.float32))
    facing_north = torch.tensor([0.0, 0.0, 0.0, math.pi / 2], dtype=torch.float64)
    assert gap_where._at_stop_line(facing_north, signals, 30) == "before a red light"
    assert gap_where._at_stop_line(facing_north, signals, 60) == "before a green light"
    facing_south = torch.tensor([0.0, 0.0, 0.0, -math.pi / 2], dtype=torch.float64)
    assert gap_where._at_stop_line(facing_south, signals, 30) is None  # the line is behind it


def test_a_stop_is_put_down_to_the_leader_at_the_gap_split_by_what_the_leader_does_in_the_log():
    from niva.data.scenario import TrafficSignals

    gap_where = load_bench("gap_where")
    A, N, T = 2, 2, 91  # rollout 0 is the log
    pose = torch.zeros(A, N, T, 4, dtype=torch.float64)
    pose[:, 1, :, 0] = 7.0  # agent 1 stands 7 m ahead of agent 0, both facing +x
    valid = torch.ones(A, N, T, dtype=torch.bool)
    speed = torch.zeros(A, N, T, dtype=torch.float64)
    speed[0, 1] = 5.0  # in the log the leader drives
    has = torch.zeros(A, T, N, dtype=torch.bool)
    has[1, :, 0] = True
    gap = torch.full((A, T, N), 2.1, dtype=torch.float64)
    leader = torch.ones(A, T, N, dtype=torch.long)
    edge = torch.full((A, N, 80), -2.0, dtype=torch.float64)
    signals = TrafficSignals(lane_id=np.zeros(0, dtype=np.int64), state=np.zeros((T, 0), dtype=np.int8),
                             stop_point=np.zeros((0, 3), dtype=np.float32))
    scene = gap_where._Scene(has, gap, leader, valid, speed, edge, pose, signals, 2.0)
    assert gap_where._stop_cause(scene, 1, 0, 40, split_leader=False) == "behind a leader"
    assert gap_where._stop_cause(scene, 1, 0, 40, split_leader=True) == "behind a leader (same, drives in the log)"
    pose[1, 1, :, 3] = math.pi  # the leader faces the follower
    speed[0, 1] = 0.0
    assert gap_where._stop_cause(scene, 1, 0, 40, split_leader=True) == "behind a leader (oncoming, stands in the log)"
    has[1, :, 0] = False
    edge[1, 0, 40 - 11] = -0.1  # 10 cm from the road edge
    assert gap_where._stop_cause(scene, 1, 0, 40, split_leader=True) == "at a road edge"
    assert gap_where._stop_cause(scene, 1, 0, 41, split_leader=True) == "neither"
