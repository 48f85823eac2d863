"""The sampler's lane-keeping rule (``niva.sim.lane_keep``): offsets from the lane centre, the steering blend, and
its wiring. A car beyond the dead zone must be steered back, one inside it or on no lane of its way left alone."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from sampler_fixtures import batch_for, one_thread, tiny_model  # noqa: F401 (autouse fixture)
from scenario_builder import two_lane_scenario

from niva.data.features import collate, scene_features
from niva.data.scenario import scenario_from_proto
from niva.model.actions import actions_to_world
from niva.sim.lane_keep import (
    lane_candidates,
    lane_offsets,
    scene_lane_segments,
    steer_to_lane,
    token_lane_segments,
)
from niva.sim.road_guard import segments_from_polylines
from niva.sim.sampler import ClosedLoopSampler, SamplerOptions

LANE = segments_from_polylines([torch.tensor([[-50.0, 0.0], [0.0, 0.0], [150.0, 0.0]])])  # along +x at y = 0
CURV = torch.full((1, 1), 0.25)


def _pose(y: float, heading: float = 0.0) -> torch.Tensor:
    return torch.tensor([[[0.0, y, 0.0, heading]]])


def _straight(dx: float = 1.0) -> torch.Tensor:
    return torch.tensor([[[dx, 0.0, 0.0, 0.0]]])


def test_the_offset_is_signed_left_positive_and_the_heading_error_lane_minus_heading():
    found, e, dth = lane_offsets(torch.tensor([[[3.0, 1.0, 0.0, 0.1], [3.0, -0.5, 0.0, 0.0]]]), LANE)
    assert found.all()
    assert torch.allclose(e, torch.tensor([[1.0, -0.5]]))
    assert torch.allclose(dth, torch.tensor([[-0.1, 0.0]]))


def test_a_lane_running_across_or_far_away_is_not_the_agents():
    found, _, _ = lane_offsets(torch.tensor([[[0.0, 0.5, 0.0, 1.2], [0.0, 3.0, 0.0, 0.0]]]), LANE)
    assert not found.any()


@pytest.mark.parametrize("y,sign", [(1.0, -1.0), (-1.0, 1.0)])
def test_a_car_off_its_lane_is_steered_back_within_its_curvature_bound(y, sign):
    out = steer_to_lane(_pose(y), _straight(), torch.ones(1, 1, dtype=torch.bool), LANE, CURV, 0.5, 0.3)
    dh = out[0, 0, 3].item()
    assert sign * dh > 0
    assert abs(dh) <= 0.25 * 1.0 + 0.004 + 1e-6
    assert math.isclose(out[0, 0, 1].item(), math.tan(0.5 * dh), rel_tol=1e-5)  # the no-slip dy


def test_inside_the_dead_zone_not_applied_or_off_the_step_is_unchanged():
    act = torch.tensor([[[1.0, 0.01, 0.0, 0.02]]])
    on = torch.ones(1, 1, dtype=torch.bool)
    assert torch.equal(steer_to_lane(_pose(0.2), act, on, LANE, CURV, 0.5, 0.3), act)
    assert torch.equal(steer_to_lane(_pose(1.0), act, ~on, LANE, CURV, 0.5, 0.3), act)
    assert torch.equal(steer_to_lane(_pose(1.0), act, on, LANE, CURV, 0.0, 0.3), act)


def test_a_drifting_car_is_held_near_its_lane():
    """A car whose own steering drifts left at a constant yaw rate: alone it leaves the lane, with the rule it stays
    within about the dead zone's reach of the centre."""
    def drive(gain: float) -> float:
        pose = _pose(0.0)
        for _ in range(80):
            act = steer_to_lane(pose, torch.tensor([[[1.0, 0.0, 0.0, 0.01]]]), torch.ones(1, 1, dtype=torch.bool),
                                LANE, CURV, gain, 0.3)
            pose = actions_to_world(pose, act)
        return pose[0, 0, 1].item()

    assert drive(0.0) > 2.5
    assert 0.0 < drive(0.5) < 0.7


def test_full_map_lanes_match_the_token_lanes_and_leave_out_nothing():
    arr = scenario_from_proto(two_lane_scenario("lk", num_agents=4))
    batch = collate([scene_features(arr, tiny_model().cfg)])
    full = scene_lane_segments([arr.map], batch.origin)
    tokens = token_lane_segments(batch)
    assert abs((full.end - full.start).norm(dim=-1)[full.valid].sum().item() - 2 * 300.0) < 1e-3
    probe = torch.cat([batch.pose[:, :, 10], batch.pose[:, :, 10] + torch.tensor([0.0, 0.8, 0.0, 0.0])], dim=1)
    f1, e1, d1 = lane_offsets(probe, full)
    f2, e2, d2 = lane_offsets(probe, tokens)
    sim = batch.valid[:, :, 10].repeat(1, 2)
    assert torch.equal(f1[sim], f2[sim]) and f1[sim].all()
    assert torch.allclose(e1[sim], e2[sim], atol=1e-3)


def test_the_sampler_keeps_vehicles_nearer_their_lanes():
    model = tiny_model(action_space="kinematic")
    arrays = [scenario_from_proto(two_lane_scenario(f"lk{i}", num_agents=4, seed=i)) for i in range(2)]
    batch = batch_for(model, arrays)
    lanes = token_lane_segments(batch)
    opts = SamplerOptions(num_rollouts=4, num_steps=30, noise="fresh", noise_scale=3.0)

    def mean_offset(res) -> float:
        B, R, N, T, _ = res.pose.shape
        pose = res.pose[..., -1, :].reshape(B, R * N, 4)
        found, e, _ = lane_offsets(pose, lanes)
        kin = (res.simulated & (batch.agent_type == 1))[:, None].expand(B, R, N).reshape(B, R * N)
        e = torch.where(found, e.abs(), torch.full_like(e, 2.5))  # no lane of its way: as far as it counts
        return float(e[kin].mean())

    free = ClosedLoopSampler(model, opts).sample(batch, [1, 2])
    kept = ClosedLoopSampler(model, dataclasses.replace(opts, lane_keep=0.5)).sample(batch, [1, 2])
    assert mean_offset(free) > 0.5  # the untrained model at 3x its noise wanders off its lane
    assert mean_offset(kept) < 0.6 * mean_offset(free)


def test_candidates_searched_ahead_give_the_offsets_of_a_full_search():
    """The sampler searches all lane segments every few steps and looks among the nearest in between: for cars
    driving along their lanes at up to 20 m/s the offsets are the full search's."""
    lanes = segments_from_polylines([torch.tensor([[x, y] for x in range(-50, 400, 2)], dtype=torch.float32)
                                     for y in (0.0, 3.5, 7.0, 10.5)])
    y = torch.tensor([0.4, 3.0, 7.9, 10.5, -0.8])
    speed = torch.tensor([20.0, 12.0, 5.0, 0.0, 15.0])
    pose = torch.stack([torch.zeros(5), y, torch.zeros(5), torch.full((5,), 0.05)], dim=-1)[None]
    cand = lane_candidates(pose, lanes, speed[None] * 0.1 * 2)
    for step in range(4):
        moved = pose.clone()
        moved[..., 0] += speed * 0.1 * step
        f1, e1, d1 = lane_offsets(moved, lanes)
        f2, e2, d2 = lane_offsets(moved, lanes, cand)
        assert f1.all() and torch.equal(f1, f2)
        assert torch.allclose(e1, e2) and torch.allclose(d1, d2)
