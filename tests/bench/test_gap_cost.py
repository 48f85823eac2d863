"""``bench/gap_cost.py``: the speed each sampler rule takes from the vehicles, counted from the actions around it."""

from __future__ import annotations

import collections
import math

import pytest
import torch
from bench_fixtures import load_bench


def test_a_capped_step_is_counted_with_its_leader_and_gap():
    gap_cost = load_bench("gap_cost")
    stats = collections.defaultdict(float)
    before = torch.zeros(1, 3, 4)
    before[0, :, 0] = torch.tensor([1.0, 1.0, 1.0])  # 10 m/s each
    after = before.clone()
    after[0, 0, 0] = 0.6  # capped by 4 m/s behind a standing same-way leader 3 m ahead
    after[0, 1, 0] = 0.9  # capped by 1 m/s behind a moving crossing leader 12 m ahead
    vehicle = torch.tensor([[True, True, False]])  # the third is not a vehicle: never counted
    after[0, 2, 0] = 0.0
    gap_cost.account(stats, "safety gap", before, after, vehicle, 0.1,
                     lead_heading=torch.tensor([[0.1, math.pi / 2, 0.0]]),
                     lead_speed=torch.tensor([[0.0, 8.0, 0.0]]), gap=torch.tensor([[3.0, 12.0, 1.0]]))
    assert stats["safety gap/vehicle steps"] == 2 and stats["safety gap/capped steps"] == 2
    assert stats["safety gap/lost"] == pytest.approx(5.0)
    assert stats["safety gap/leader same way, stands/lost"] == pytest.approx(4.0)
    assert stats["safety gap/leader other way, moves/lost"] == pytest.approx(1.0)
    assert stats["safety gap/gap 0-5 m/lost"] == pytest.approx(4.0)
    assert stats["safety gap/gap 10-20 m/lost"] == pytest.approx(1.0)
    lines = gap_cost.report(stats)
    assert lines[0].startswith("safety gap: caps 1.000 of the 2 vehicle steps with a leader, 2.50 m/s")
    assert any("leader same way, stands" in line and "0.800" in line for line in lines)


def test_the_wrappers_see_every_rule_call_and_are_removed_after(monkeypatch):
    from sampler_fixtures import scenarios, tiny_model

    from niva.data.features import collate
    from niva.sim.control_study import feature_config
    from niva.sim.sampler import ClosedLoopSampler, SamplerOptions

    gap_cost = load_bench("gap_cost")
    from niva.data.features import scene_features

    model = tiny_model(action_space="kinematic")
    arrays = scenarios(1)
    batch = collate([scene_features(a, feature_config(model.cfg, a)) for a in arrays])
    original = ClosedLoopSampler._keep_gap
    stats = collections.defaultdict(float)
    with gap_cost.instrumented(stats):
        sampler = ClosedLoopSampler(model, SamplerOptions(num_rollouts=2, num_steps=5, safety_gap=2.0,
                                                          red_light_brake=3.0))
        sampler.sample(batch, [0])
    assert ClosedLoopSampler._keep_gap is original
    assert stats["red light/vehicle steps"] > 0  # one call per emitted step
    assert "safety gap/vehicle steps" in stats
