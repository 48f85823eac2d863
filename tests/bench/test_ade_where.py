"""``bench/ade_where.py``: a rollout's displacement from the log split along and across the logged heading, and the
gap_where stall reason "before a stop line" read from the logged signal states."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest
import torch

BENCH = Path(__file__).resolve().parents[2] / "bench"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"bench_{name}", BENCH / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _log_heading_north() -> torch.Tensor:
    """One agent driving north at 5 m/s for 91 steps: x, y, z, heading [91, 4]."""
    t = torch.arange(91, dtype=torch.float64)
    return torch.stack([torch.zeros_like(t), 0.5 * t, torch.zeros_like(t), torch.full_like(t, math.pi / 2)], -1)


def test_an_error_ahead_of_the_log_is_along_track_and_one_beside_it_cross_track():
    ade_where = _load("ade_where")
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
    ade_where = _load("ade_where")
    log = _log_heading_north()
    sim = log.clone()
    sim[11:51, 1] += 1.0
    sim[51:, 1] += 100.0  # where the log is invalid: not scored
    valid = torch.ones(1, 91, dtype=torch.bool)
    valid[0, 51:] = False
    ade, along, _ = ade_where.errors(torch.stack([log, sim])[:, None], valid)
    assert float(ade[0, 0]) == pytest.approx(1.0) and float(along[0, 0]) == pytest.approx(1.0)


def test_total_turn_is_the_wrapped_heading_change_over_the_future():
    ade_where = _load("ade_where")
    heading = torch.zeros(2, 91, dtype=torch.float64)
    heading[0, 10:] = torch.linspace(3.0, 3.0 + math.pi / 2, 81, dtype=torch.float64)  # a left turn across +-pi
    valid = torch.ones(2, 91, dtype=torch.bool)
    turn = ade_where.total_turn(heading, valid)
    assert turn.tolist() == pytest.approx([math.pi / 2, 0.0])


def test_a_stalled_vehicle_is_put_down_to_the_stop_line_ahead_and_its_logged_light():
    from niva.data.scenario import TrafficSignals

    gap_where = _load("gap_where")
    state = np.full((91, 2), 6, dtype=np.int8)  # GO
    state[:50, 0] = 4  # lane 0 red until step 50
    signals = TrafficSignals(lane_id=np.array([1, 2]), state=state,
                             stop_point=np.array([[0.0, 10.0, 0.0], [50.0, 50.0, 0.0]], dtype=np.float32))
    facing_north = torch.tensor([0.0, 0.0, 0.0, math.pi / 2], dtype=torch.float64)
    assert gap_where._at_stop_line(facing_north, signals, 30) == "before a red light"
    assert gap_where._at_stop_line(facing_north, signals, 60) == "before a green light"
    facing_south = torch.tensor([0.0, 0.0, 0.0, -math.pi / 2], dtype=torch.float64)
    assert gap_where._at_stop_line(facing_south, signals, 30) is None  # the line is behind it
