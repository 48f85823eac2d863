"""The sampler's road-keeping rule (``niva.sim.road_guard``): signed distances, the guard itself, and its wiring.

The rule must never take a vehicle's box further off the road, leave steps that stay on the road untouched, and
be off by default (the learned model alone).
"""

from __future__ import annotations

import math

import pytest
import torch
from model_fixtures import tiny_config
from scenario_builder import full_scenario

from niva.data.features import collate, scene_features
from niva.data.scenario import scenario_from_proto
from niva.model.actions import actions_to_world
from niva.model.config import NivaConfig
from niva.sim.road_guard import (
    _box_offroad,
    keep_on_road,
    road_edge_segments,
    scene_edge_segments,
    segments_from_polylines,
    signed_edge_distance,
)
from niva.sim.sampler import SamplerOptions

# one straight edge along +x at y = 0: the road is on its left (y > 0), as WOMD orients road edges
EDGE = segments_from_polylines([torch.tensor([[-50.0, 0.0], [0.0, 0.0], [50.0, 0.0]])])
SIZE = torch.tensor([[[4.0, 2.0, 1.5]]])


def test_signed_distance_is_negative_on_the_road():
    pts = torch.tensor([[[3.0, 1.0], [3.0, -2.0], [0.0, 0.5]]])
    d = signed_edge_distance(pts, EDGE)
    assert torch.allclose(d, torch.tensor([[-1.0, 2.0, -0.5]]))


def test_no_segment_means_nothing_to_leave():
    none = EDGE._replace(valid=torch.zeros_like(EDGE.valid))
    d = signed_edge_distance(torch.zeros(1, 2, 2), none)
    assert torch.isinf(d).all() and (d < 0).all()


def test_the_side_at_a_corner_follows_its_convexity():
    # a road turning left around a convex corner at (0, 0): edge (-50,0) -> (0,0) -> (0,50), road on the left
    corner = segments_from_polylines([torch.tensor([[-50.0, 0.0], [0.0, 0.0], [0.0, 50.0]])])
    inside, outside = torch.tensor([[[-1.0, 1.0]]]), torch.tensor([[[1.0, -1.0]]])
    assert signed_edge_distance(inside, corner).item() < 0
    assert signed_edge_distance(outside, corner).item() > 0
    # beyond the vertex, where only the corner point is nearest: still decided by the corner, not one segment
    assert signed_edge_distance(torch.tensor([[[2.0, -0.5]]]), corner).item() > 0


def _pose(y: float, heading: float) -> torch.Tensor:
    return torch.tensor([[[0.0, y, 0.0, heading]]])


def test_a_step_across_the_edge_is_replaced_by_one_that_stays_on():
    last = _pose(2.0, -0.6)  # 2 m left of the edge, heading towards it
    action = torch.tensor([[[2.5, 0.0, 0.0, -0.05]]])
    before = _box_offroad(actions_to_world(last, action), SIZE[..., :2], EDGE)
    assert before.item() > 0.05  # the sampled step would put a corner off the road
    out = keep_on_road(last, action, SIZE, torch.tensor([[True]]), EDGE)
    after = _box_offroad(actions_to_world(last, out), SIZE[..., :2], EDGE)
    now = _box_offroad(last, SIZE[..., :2], EDGE)
    assert after.item() <= max(now.item(), 0.0)
    assert not torch.equal(out, action)
    assert math.isclose(out[0, 0, 1].item(), out[0, 0, 0].item() * math.tan(0.5 * out[0, 0, 3].item()), rel_tol=1e-5)


def test_a_box_does_not_creep_off_the_road_step_by_step():
    # heading slightly towards the edge, many small steps: any slack per step would ratchet the box off the road
    pose = _pose(1.6, -0.2)
    assert _box_offroad(pose, SIZE[..., :2], EDGE).item() < 0  # starts on the road
    action = torch.tensor([[[1.0, 0.0, 0.0, -0.01]]])
    worst = -math.inf
    for _ in range(40):
        step = keep_on_road(pose, action, SIZE, torch.tensor([[True]]), EDGE)
        pose = actions_to_world(pose, step)
        worst = max(worst, _box_offroad(pose, SIZE[..., :2], EDGE).item())
    assert worst <= 0.0
    assert pose[0, 0, 0].item() > 10.0  # it kept driving along the edge rather than stopping at once


def _drive_along_the_edge(heading: float, pivot: float) -> torch.Tensor:
    """A car touching the edge (its near corner 2 cm inside) and pointing slightly towards it, whose model steers
    gently away (+0.01 rad a step): 40 guarded steps of 0.8 m."""
    size = torch.tensor([[[4.8, 2.0, 1.5]]])
    pose = _pose(1.0 + 0.02 - 2.4 * math.sin(heading), heading)
    action = torch.tensor([[[0.8, 0.0, 0.0, 0.01]]])
    for _ in range(40):
        step = keep_on_road(pose, action, size, torch.tensor([[True]]), EDGE, pivot=pivot)
        pose = actions_to_world(pose, step)
        assert _box_offroad(pose, size[..., :2], EDGE).item() <= 1e-6
    return pose


def test_a_car_at_the_edge_drives_on_along_it_when_its_box_may_turn_about_the_rear_axle():
    # about its centre every turn swings a corner off (away: the rear one; towards: the front one), so the car stood
    # still at the edge for the rest of the rollout; turning about a rear pivot, or holding its heading, it drives on
    for heading in (-0.05, -0.1):
        assert _drive_along_the_edge(heading, pivot=0.0)[0, 0, 0].item() < 8.0  # stood still within 10 steps
        assert _drive_along_the_edge(heading, pivot=0.3)[0, 0, 0].item() > 30.0


def test_a_pivot_of_zero_is_the_rule_as_before():
    last = _pose(2.0, -0.6)
    action = torch.tensor([[[2.5, 0.0, 0.0, -0.05]]])
    assert torch.equal(keep_on_road(last, action, SIZE, torch.tensor([[True]]), EDGE),
                       keep_on_road(last, action, SIZE, torch.tensor([[True]]), EDGE, pivot=0.0))
    turned = keep_on_road(last, action, SIZE, torch.tensor([[True]]), EDGE, pivot=0.3)
    after = _box_offroad(actions_to_world(last, turned), SIZE[..., :2], EDGE)
    assert after.item() <= 0.0


def test_a_box_already_off_goes_no_further_off():
    last = _pose(0.5, -0.3)  # a corner already over the edge
    now = _box_offroad(last, SIZE[..., :2], EDGE).item()
    assert now > 0
    action = torch.tensor([[[1.5, 0.0, 0.0, -0.1]]])
    out = keep_on_road(last, action, SIZE, torch.tensor([[True]]), EDGE)
    assert _box_offroad(actions_to_world(last, out), SIZE[..., :2], EDGE).item() <= now + 1e-6


def test_steps_that_stay_on_the_road_and_unguarded_agents_are_untouched():
    last = torch.cat([_pose(6.0, 0.0), _pose(2.0, -0.6)], dim=1)  # far inside; heading off but not guarded
    action = torch.tensor([[[2.0, 0.0, 0.0, 0.01], [2.5, 0.0, 0.0, -0.05]]])
    size = SIZE.expand(1, 2, 3)
    out = keep_on_road(last, action, size, torch.tensor([[True, False]]), EDGE)
    assert torch.equal(out, action)


def test_road_edges_of_a_scene_in_the_model_frame():
    arr = scenario_from_proto(full_scenario())
    cfg = tiny_config()
    batch = collate([scene_features(arr, cfg)])
    segs = road_edge_segments(batch)
    assert segs.valid.any()
    length = (segs.end - segs.start).norm(dim=-1)[segs.valid].sum().item()
    assert abs(length - 30.0) < 1.0  # the fixture's one 30 m road edge, and nothing else
    # every logged vehicle of the fixture drives on its lanes, i.e. left of the edge
    on = batch.valid[:, :, 10] & (batch.agent_type == 1)
    assert int(segs.has_prev.sum()) == int(segs.valid.sum()) - 1  # one polyline: every segment but the first
    d = _box_offroad(batch.pose[:, :, 10], batch.size[..., :2], segs)
    assert (d[on] < 0).all()


def test_full_map_edges_equal_the_token_edges_where_both_exist():
    arr = scenario_from_proto(full_scenario())
    batch = collate([scene_features(arr, tiny_config())])
    full = scene_edge_segments([arr.map], batch.origin)
    tokens = road_edge_segments(batch)
    assert abs((full.end - full.start).norm(dim=-1)[full.valid].sum().item() - 30.0) < 1e-3
    probe = batch.pose[:, :, 10, :2]  # same sides and distances from either source
    assert torch.allclose(signed_edge_distance(probe, full), signed_edge_distance(probe, tokens), atol=1e-3)
    two = scene_edge_segments([arr.map, arr.map], batch.origin.repeat(2, 1))
    assert two.start.shape[0] == 2 and torch.equal(two.valid[0], two.valid[1])


def test_off_by_default_and_a_sampling_field():
    assert SamplerOptions().road_guard is False
    assert NivaConfig().sample_road_guard is False
    from niva.model.config import SAMPLING_FIELDS

    assert "sample_road_guard" in SAMPLING_FIELDS  # changing it never changes the trained function's fingerprint


# --- centre lines (SamplerOptions.centre_line_guard) ---------------------------------------------------------------
# a solid yellow line along +x at y = 0 from x = -50 to 50, traffic on both sides
LINE = EDGE


def test_beyond_a_lines_open_end_nothing_is_divided():
    beyond, alongside = torch.tensor([[[55.0, 1.0]]]), torch.tensor([[[45.0, -1.0]]])
    assert math.isfinite(signed_edge_distance(beyond, LINE).item())  # an edge keeps its half-plane past the end
    assert signed_edge_distance(beyond, LINE, open_ends=True).item() == -math.inf
    assert signed_edge_distance(alongside, LINE, open_ends=True).item() == pytest.approx(1.0)


def _corner_sides(pose: torch.Tensor) -> torch.Tensor:
    """y of the box corners [4] (the line is y = 0)."""
    from niva.sim.road_guard import box_corners

    return box_corners(pose, SIZE[..., :2])[0, 0, :, 1]


@pytest.mark.parametrize("y,heading,turn", [(1.6, -0.15, -0.05), (-1.6, 0.15, 0.05)])
def test_a_step_across_a_centre_line_is_refused_from_either_side(y, heading, turn):
    last = _pose(y, heading)
    action = torch.tensor([[[2.5, 0.0, 0.0, turn]]])
    side = math.copysign(1.0, y)
    assert (side * _corner_sides(actions_to_world(last, action)) < -0.05).any()  # the sampled step crosses
    out = keep_on_road(last, action, SIZE, torch.tensor([[True]]), None, lines=LINE)
    assert not torch.equal(out, action)
    assert (side * _corner_sides(actions_to_world(last, out)) >= -1e-6).all()  # every corner on its own side
    assert out[0, 0, 0].item() > 1.0  # by steering along the line, not by stopping


def test_a_turn_past_a_centre_lines_end_is_left_alone():
    last = torch.tensor([[[53.0, 1.5, 0.0, -math.pi / 2]]])  # beyond the end, heading across its extension
    action = torch.tensor([[[2.5, 0.0, 0.0, 0.0]]])
    assert torch.equal(keep_on_road(last, action, SIZE, torch.tensor([[True]]), None, lines=LINE), action)


def test_road_edges_and_centre_lines_are_kept_together():
    # 2 m left of the line heading for it; a road edge at y = 4 on the other side: the step must satisfy both
    edge = segments_from_polylines([torch.tensor([[50.0, 4.0], [-50.0, 4.0]])])  # road on its left: y < 4
    last = _pose(2.0, -0.6)
    action = torch.tensor([[[2.5, 0.0, 0.0, -0.05]]])
    out = keep_on_road(last, action, SIZE, torch.tensor([[True]]), edge, lines=LINE)
    after = actions_to_world(last, out)
    assert (_corner_sides(after) >= -1e-6).all() and _box_offroad(after, SIZE[..., :2], edge).item() <= 0.0


def _with_centre_line(proto):
    from scenario_builder import feature
    from waymo_open_dataset.protos import map_pb2

    xs = [float(x) for x in range(-100, 201, 10)]
    proto.map_features.append(feature(9, "road_line", [(x, 2.0) for x in xs],
                                      type=map_pb2.RoadLine.TYPE_SOLID_DOUBLE_YELLOW))
    return proto


def test_full_map_centre_lines_equal_the_token_lines():
    from niva.data.features import centre_line_token_mask

    arr = scenario_from_proto(full_scenario())  # its one solid double yellow line: 20 m at y = 1.75
    batch = collate([scene_features(arr, tiny_config())])
    full = scene_edge_segments([arr.map], batch.origin, centre_lines=True)
    tokens = road_edge_segments(batch, centre_line_token_mask)
    assert abs((full.end - full.start).norm(dim=-1)[full.valid].sum().item() - 20.0) < 1e-3
    probe = batch.pose[:, :, 10, :2]
    assert torch.allclose(signed_edge_distance(probe, full), signed_edge_distance(probe, tokens), atol=1e-3)


def test_the_sampler_keeps_vehicles_on_their_side_of_a_centre_line():
    import dataclasses

    from sampler_fixtures import batch_for, tiny_model
    from scenario_builder import two_lane_scenario

    from niva.data.features import centre_line_token_mask
    from niva.sim.sampler import ClosedLoopSampler

    model = tiny_model(action_space="kinematic")
    arrays = [scenario_from_proto(_with_centre_line(two_lane_scenario(f"cl{i}", num_agents=4, seed=i)))
              for i in range(2)]
    batch = batch_for(model, arrays)
    lines = road_edge_segments(batch, centre_line_token_mask)
    assert lines.valid.any()
    opts = SamplerOptions(num_rollouts=4, num_steps=30, noise="fresh", noise_scale=3.0)

    def crossings(res) -> int:
        B, R, N, T, _ = res.pose.shape
        kin = (res.simulated & (batch.agent_type == 1))[:, None, :, None].expand(B, R, N, T)
        y = res.pose[..., 1] - lines.start[:, None, None, None, 0, 1]  # the line: y = const in each scene
        start = torch.sign(batch.pose[:, :, 10, 1] - lines.start[:, None, 0, 1])[:, None, :, None]
        return int(((y * start < 0) & kin).sum())

    free = ClosedLoopSampler(model, opts).sample(batch, [1, 2])
    kept = ClosedLoopSampler(model, dataclasses.replace(opts, centre_line_guard=True)).sample(batch, [1, 2])
    assert crossings(free) > 0  # the untrained model at 3x its noise drives across
    assert crossings(kept) == 0
