"""The model options beyond the paper: the kinematic action space and the conditional intention prior, each
honoured, exact where it must be, and the paper's way unchanged when they are off."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from sampler_fixtures import batch_for, one_thread, scenarios, tiny_model  # noqa: F401 (autouse fixture)

from niva.model.actions import (
    MAX_REVERSE_STEP,
    STANDSTILL_DH,
    actions_to_world,
    is_kinematic,
    kinematic_action,
    kinematic_observation,
    max_curvature,
    world_to_actions,
)
from niva.model.config import NivaConfig
from niva.sim.sampler import ClosedLoopSampler, SamplerOptions, draw_factors


def _arc(steps: int = 30, speed: float = 8.0, yaw_rate: float = 0.15, dt: float = 0.1) -> torch.Tensor:
    """Poses [1, 1, T, 4] of a no-slip drive: accelerating along an arc."""
    pose = torch.zeros(4)
    out = [pose]
    for k in range(steps - 1):
        v = speed + 0.2 * k
        dh = yaw_rate * dt
        ds = v * dt
        pose = actions_to_world(pose, torch.tensor([ds, ds * math.tan(dh / 2), 0.01, dh]))
        out.append(pose)
    return torch.stack(out)[None, None]


def test_kinematic_observation_inverts_a_no_slip_log_exactly():
    poses = _arc()
    actions, valid = world_to_actions(poses)
    kin = torch.ones(1, 1, dtype=torch.bool)
    obs, obs_valid = kinematic_observation(actions, valid, kin)
    assert not bool(obs_valid[0, 0, 1]) and bool(obs_valid[0, 0, 2:].all())  # dv needs two steps
    torch.testing.assert_close(obs[0, 0, 2:, 0], actions[0, 0, 2:, 0] - actions[0, 0, 1:-1, 0])
    # integrating the observations back with the motion model reproduces the logged poses
    curvature = max_curvature(torch.ones(1, dtype=torch.long))
    prev_dx, pose, rebuilt = actions[0, 0, 1, 0], poses[0, 0, 1], []
    for t in range(2, poses.shape[2]):
        a = kinematic_action(obs[0, 0, t], prev_dx, kin[0, 0], curvature[0])
        pose = actions_to_world(pose, a)
        prev_dx = a[0]
        rebuilt.append(pose)
    torch.testing.assert_close(torch.stack(rebuilt), poses[0, 0, 2:], atol=1e-4, rtol=0)


def test_kinematic_action_is_physically_possible():
    kin = torch.ones(5, dtype=torch.bool)
    curvature = max_curvature(torch.tensor([1, 1, 1, 3, 3]))
    obs = torch.tensor([[-0.5, 0.3, 0.0, 0.4],    # brake past standstill, slide sideways, spin
                        [0.0, 0.2, 0.0, 0.3],     # standing still, spin
                        [0.1, -0.2, 0.0, 0.5],    # slow, sharp turn
                        [0.0, 0.0, 0.0, -0.2],
                        [0.05, 0.0, 0.0, 0.02]])
    prev_dx = torch.tensor([0.2, 0.0, 0.3, 0.0, 0.5])
    a = kinematic_action(obs, prev_dx, kin, curvature)
    assert bool((a[:, 0] >= -MAX_REVERSE_STEP - 1e-7).all())  # never backwards beyond jitter
    assert float(a[0, 0]) == pytest.approx(-MAX_REVERSE_STEP)
    assert bool((a[:, 3].abs() <= curvature * a[:, 0].abs() + STANDSTILL_DH + 1e-7).all())  # bounded curvature
    torch.testing.assert_close(a[:, 1], a[:, 0] * torch.tan(a[:, 3] / 2))  # no slip
    assert float(a[1, 3].abs()) <= STANDSTILL_DH + 1e-7  # a standing car does not turn on the spot
    # other agent types take the observation as it is (pedestrians keep displacements)
    ped = kinematic_action(obs, prev_dx, torch.zeros(5, dtype=torch.bool), curvature)
    assert torch.equal(ped, obs)


def test_config_rejects_unknown_options():
    with pytest.raises(ValueError, match="action_space"):
        NivaConfig(action_space="bicycle")
    with pytest.raises(ValueError, match="intention_prior"):
        NivaConfig(intention_prior="learned")
    assert NivaConfig().action_space == "displacement" and NivaConfig().intention_prior == "global"  # the paper


def test_kinematic_targets_are_used_for_vehicles_only():
    model = tiny_model(action_space="kinematic")
    batch = batch_for(model, scenarios(1))
    actions, valid = world_to_actions(batch.pose, batch.valid)
    obs, obs_valid = model.observations(actions, valid, batch.agent_type)
    paper = tiny_model()
    plain, plain_valid = paper.observations(actions, valid, batch.agent_type)
    kin = model.kinematic_mask(batch.agent_type)
    assert bool(kin.any())
    # the non-kinematic agents (and every component but the first) are the paper's normalised actions
    torch.testing.assert_close(obs[~kin], plain[~kin])
    torch.testing.assert_close(obs[kin][..., 1:], plain[kin][..., 1:] * obs_valid[kin][..., None])
    expect = (actions[..., 0] - torch.nn.functional.pad(actions[..., :-1, 0], (1, 0))) / model.cfg.kinematic_dv_scale
    torch.testing.assert_close(obs[kin][..., 0], (expect * obs_valid)[kin])


@pytest.mark.parametrize("noise", ["fixed", "fresh"])
def test_kinematic_sampler_cached_equals_reencoding_and_obeys_the_motion_model(noise):
    model = tiny_model(action_space="kinematic", intention_prior="conditional")
    batch = batch_for(model, scenarios(2))
    opts = SamplerOptions(num_rollouts=3, num_steps=12, noise=noise)
    cached = ClosedLoopSampler(model, opts).sample(batch, [1, 2])
    reenc = ClosedLoopSampler(model, dataclasses.replace(opts, cached=False)).sample(batch, [1, 2])
    torch.testing.assert_close(cached.pose, reenc.pose, atol=1e-4, rtol=0)
    # every simulated vehicle moves along its heading (no slip, no reversing beyond jitter)
    B, R, N, T, _ = cached.pose.shape
    start = batch.pose[:, None, :, 10].expand(B, R, N, 4)
    seq = torch.cat([start[:, :, :, None], cached.pose], dim=3)
    acts, _ = world_to_actions(seq)
    kin = (model.kinematic_mask(batch.agent_type) & cached.simulated)[:, None].expand(B, R, N)
    a = acts[..., 1:, :][kin]  # [agents, T, 4]
    assert a.numel() > 0
    assert bool((a[..., 0] >= -MAX_REVERSE_STEP - 1e-5).all())
    torch.testing.assert_close(a[..., 1], a[..., 0] * torch.tan(a[..., 3] / 2), atol=1e-4, rtol=0)


def test_conditional_prior_is_per_agent_and_trained():
    model = tiny_model(intention_prior="conditional")
    batch = batch_for(model, scenarios(2))
    with torch.no_grad():
        model.intention_cond.mlp.fc2.weight.normal_(0.0, 1.0)  # break the uniform start
    log_p = model.intention_log_prior(batch)
    B, N = batch.agent_mask.shape
    assert log_p.shape == (B, N, model.cfg.num_intentions)
    torch.testing.assert_close(log_p.exp().sum(-1), torch.ones(B, N))
    assert not torch.allclose(log_p[0, 0], log_p[0, 1])  # it depends on the agent
    # an agent seen by "now" gets a prior of its history only: scrambling the future changes nothing for it (an
    # agent that enters later is read at its first step, its own "now"; padding rows are meaningless)
    poisoned = dataclasses.replace(batch, pose=batch.pose.clone())
    poisoned.pose[:, :, 11:] += 50.0
    seen = batch.valid[:, :, :11].any(-1)
    seen &= batch.agent_mask
    torch.testing.assert_close(model.intention_log_prior(poisoned)[seen], log_p[seen])
    # the loss trains it (KL(q(z) || p(z | ...)) has a gradient into the prior's parameters)
    model.train()
    loss, _ = model.loss(batch)
    loss.backward()
    assert model.intention_cond.mlp.fc2.weight.grad.abs().sum() > 0
    assert model.intention_logits.grad is None or float(model.intention_logits.grad.abs().sum()) == 0.0


def test_sampler_draws_intentions_from_the_conditional_prior():
    model = tiny_model(intention_prior="conditional")
    batch = batch_for(model, scenarios(2))
    with torch.no_grad():  # a prior certain of intention 2 for every agent
        model.intention_cond.mlp.fc2.bias.copy_(torch.tensor([-30.0, -30.0, 30.0]))
    res = ClosedLoopSampler(model, SamplerOptions(num_rollouts=4, num_steps=2)).sample(batch, [1, 2])
    assert bool((res.intention[batch.agent_mask[:, None].expand_as(res.intention)] == 2).all())
    # the global prior keeps the paper's draws exactly
    paper = tiny_model()
    counts = [int(c) for c in batch.agent_mask.sum(1)]
    opts = SamplerOptions(num_rollouts=4, num_steps=2)
    a = draw_factors(paper, counts, batch.agent_mask.shape[1], [1, 2], opts)
    b = ClosedLoopSampler(paper, opts).draw(batch, [1, 2])
    assert torch.equal(a.intention, b.intention) and torch.equal(a.noise, b.noise)


def _vehicle_steps(model, batch, res):
    B, R, N, T, _ = res.pose.shape
    start = batch.pose[:, None, :, 10].expand(B, R, N, 4)
    acts, _ = world_to_actions(torch.cat([start[:, :, :, None], res.pose], dim=3))
    kin = (is_kinematic(batch.agent_type) & res.simulated)[:, None].expand(B, R, N)
    return acts[..., 1:, :][kin]


def test_constraints_option_projects_displacement_steps():
    model = tiny_model()
    batch = batch_for(model, scenarios(2))
    opts = SamplerOptions(num_rollouts=3, num_steps=10, noise="fresh")
    free = _vehicle_steps(model, batch, ClosedLoopSampler(model, opts).sample(batch, [1, 2]))
    held = _vehicle_steps(model, batch, ClosedLoopSampler(model, dataclasses.replace(opts, constraints=True))
                          .sample(batch, [1, 2]))
    slip = lambda a: (a[..., 1] - a[..., 0] * torch.tan(a[..., 3] / 2)).abs().max()  # noqa: E731
    assert float(slip(free)) > 1e-3  # the paper's space slides sideways under noise ...
    assert float(slip(held)) < 1e-4  # ... the projected one does not
    assert bool((held[..., 0] >= -MAX_REVERSE_STEP - 1e-5).all())


def test_recovery_actions_of_the_log_itself_are_its_actions():
    from niva.model.actions import recovery_actions

    poses = _arc()
    valid = torch.ones(poses.shape[:-1], dtype=torch.bool)
    a, av = world_to_actions(poses, valid)
    r, rv = recovery_actions(poses, valid, poses, valid)
    torch.testing.assert_close(r, a)
    assert torch.equal(rv, av)
    # from an offset state the recovery step points back at the logged pose
    off = poses.clone()
    off[..., 5, 1] += 0.5
    r, _ = recovery_actions(off, valid, poses, valid)
    torch.testing.assert_close(actions_to_world(off[0, 0, 5], r[0, 0, 6]), poses[0, 0, 6], atol=1e-5, rtol=0)


@pytest.mark.parametrize("space,target", [("kinematic", "best"), ("displacement", "recovery")])
def test_guided_rollout_keeps_the_history_stays_nearer_the_log_and_trains(space, target):
    from niva.model.finetune import finetune_loss, guided_rollout

    model = tiny_model(action_space=space)
    batch = batch_for(model, scenarios(2))
    g = torch.Generator().manual_seed(0)
    pose1, valid1 = guided_rollout(model, batch, candidates=1, generator=g)  # K = 1: the mean rollout
    pose8, valid8 = guided_rollout(model, batch, candidates=16, generator=g)
    assert torch.equal(pose8[:, :, :11], batch.pose[:, :, :11]) and torch.equal(valid8, valid1)
    sim = batch.agent_mask & batch.valid[:, :, 10]
    ok = batch.valid[:, :, 11:] & sim[..., None]
    err = lambda p: (p[:, :, 11:, :2] - batch.pose[:, :, 11:, :2]).norm(dim=-1)[ok].mean()  # noqa: E731
    assert float(err(pose8)) < float(err(pose1))  # choosing the closest candidate keeps the rollout near the log
    model.train()
    loss, logs = finetune_loss(model, batch, candidates=4, generator=g, target=target)
    assert torch.isfinite(loss) and float(logs["steps"]) > 0
    loss.backward()
    assert any(p.grad is not None and float(p.grad.abs().sum()) > 0 for p in model.blocks.parameters())


def test_leader_features_see_the_car_ahead_and_the_red_light():
    from niva.data.features import context_features

    # agent 0 at x = 0 heading +x at 10 m/s; agent 1 20 m ahead at 6 m/s; agent 2 beside agent 0 (another lane)
    T = 3
    pose = torch.zeros(1, 3, T, 4)
    for t in range(T):
        pose[0, 0, t, 0] = 1.0 * t
        pose[0, 1, t, 0] = 20.0 + 0.6 * t
        pose[0, 2, t, :2] = torch.tensor([5.0 + t, 3.7])
    valid = torch.ones(1, 3, T, dtype=torch.bool)
    size = torch.tensor([[[4.5, 2.0, 1.5]] * 3])
    sig_pose = torch.tensor([[[40.0, 0.0, 0.0], [40.0, 3.7, math.pi]]])  # a stop line ahead; one facing the other way
    sig_state = torch.full((1, T, 2), 4)  # STOP
    f = context_features(pose, valid, size, sig_pose, sig_state)
    assert f.shape == (1, 3, T, 5)
    has, gap, rel, red, red_d = f[0, 0, -1]
    assert float(has) == 1.0
    assert float(gap) * 20 == pytest.approx(20.0 + 1.2 - 2.0 - 4.5, abs=1e-4)  # bumper to bumper
    assert float(rel) * 10 == pytest.approx(6.0 - 10.0, abs=1e-3)
    assert float(red) == 1.0 and float(red_d) * 20 == pytest.approx(38.0, abs=1e-4)
    assert float(f[0, 1, -1, 0]) == 0.0 and float(f[0, 1, -1, 1]) == 3.0  # nobody ahead of the leader
    assert float(f[0, 2, -1, 3]) == 0.0  # the other lane's agent does not see a stop line facing it the other way
    green = context_features(pose, valid, size, sig_pose, torch.full((1, T, 2), 6))
    assert float(green[0, 0, -1, 3]) == 0.0


def test_lane_features_offset_heading_error_and_the_turn_ahead():
    from niva.data.features import lane_features

    # a lane along +x (tokens every 7 m) that curves left after x = 21; the agent 0.6 m left of it, yawed 0.1 rad
    cents = [(7.0 * k, 0.0, 0.0) for k in range(4)] + [(29.0, 2.0, 0.8)]
    map_pose = torch.tensor([cents])
    lanes = torch.ones(1, len(cents), dtype=torch.bool)
    pose = torch.tensor([[[[14.0, 0.6, 0.0, 0.1]], [[20.0, 0.0, 0.0, 0.0]]]])  # [B=1, N=2, T=1, 4]
    f = lane_features(pose, torch.ones(1, 2, 1, dtype=torch.bool), map_pose, lanes)
    found, off, err, ahead = f[0, 0, 0]
    assert float(found) == 1.0
    assert float(off) * 2 == pytest.approx(0.6, abs=1e-5)  # left of the lane: positive
    assert float(err) * 0.5 == pytest.approx(-0.1, abs=1e-5)  # the lane points 0.1 rad right of the heading
    assert float(f[0, 1, 0, 3]) * 0.5 == pytest.approx(0.8, abs=1e-4)  # 9 m ahead the lane curves left
    other_way = lane_features(pose.clone().index_fill_(-1, torch.tensor([3]), math.pi),
                              torch.ones(1, 2, 1, dtype=torch.bool), map_pose, lanes)
    assert float(other_way[0, 0, 0, 0]) == 0.0  # a lane running the other way is not the agent's


def test_speed_limit_features_add_the_lanes_limit_to_map_tokens_and_lane_features():
    from niva.data.features import MPH, SPEED_LIMIT_SCALE, collate, lane_features, lane_mask, scene_features

    arr = scenarios(1)[0]  # two lanes posted at 25 mph, two road edges
    plain = tiny_model(lane_features=True, action_space="kinematic")
    on = tiny_model(lane_features=True, action_space="kinematic", speed_limit_features=True)
    f0, f1 = scene_features(arr, plain.cfg), scene_features(arr, on.cfg)
    assert f1.map_feat.shape[1] == f0.map_feat.shape[1] + 1
    assert (f1.map_feat[:, :-1] == f0.map_feat).all()  # the paper's columns unchanged
    lane = lane_mask(torch.as_tensor(f1.map_type)[None], torch.ones(1, len(f1.map_type), dtype=torch.bool))[0]
    assert lane.any() and (~lane).any()
    limit = 25.0 * MPH / SPEED_LIMIT_SCALE
    assert torch.allclose(torch.as_tensor(f1.map_feat[:, -1])[lane], torch.tensor(limit))
    assert (f1.map_feat[:, -1][~lane.numpy()] == 0).all()
    b = collate([f1])
    lf = lane_features(b.pose, b.valid, b.map_pose, lane_mask(b.map_type, b.map_mask), b.map_feat[..., -1])
    assert lf.shape[-1] == 5
    on_lane = lf[..., 0] > 0
    assert on_lane.any() and torch.allclose(lf[..., 4][on_lane], torch.tensor(limit))
    # honoured: the same weights predict differently when the posted limit changes
    b2 = dataclasses.replace(b, map_feat=b.map_feat.clone())
    b2.map_feat[..., -1] *= 2.0
    with torch.no_grad():
        loss1, _ = on(b)
        loss2, _ = on(b2)
    assert float(loss1) != float(loss2)
    assert on.map_encoder.mlp.fc1.in_features == plain.map_encoder.mlp.fc1.in_features + 1


@pytest.mark.parametrize("changes", [dict(leader_features=True),
                                     dict(leader_features=True, lane_features=True, action_space="kinematic"),
                                     dict(lane_features=True, speed_limit_features=True, action_space="kinematic")])
def test_context_features_cached_equals_reencoding(changes):
    model = tiny_model(**changes)
    batch = batch_for(model, scenarios(2))
    opts = SamplerOptions(num_rollouts=2, num_steps=8, noise="fresh")
    cached = ClosedLoopSampler(model, opts).sample(batch, [1, 2])
    reenc = ClosedLoopSampler(model, dataclasses.replace(opts, cached=False)).sample(batch, [1, 2])
    torch.testing.assert_close(cached.pose, reenc.pose, atol=1e-4, rtol=0)


def test_cpu_profile_yaml_is_the_python_profile():
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    assert NivaConfig.profile("cpu") == NivaConfig.from_overrides("paper", config_file=root / "configs/train_cpu.yaml")


def test_cap_to_gap_stops_a_follower_short_of_its_leader():
    from niva.model.actions import cap_to_gap

    action = torch.tensor([[1.5, 0.0, 0.0, 0.02], [1.5, 0.0, 0.0, 0.0], [0.2, 0.0, 0.0, 0.0], [1.5, 0.0, 0.0, 0.0]])
    gap = torch.tensor([2.0, 0.5, 2.0, 0.5])
    lead_dx = torch.tensor([0.0, 0.0, 0.0, 1.0])
    apply = torch.tensor([True, True, True, False])
    out = cap_to_gap(action, gap, lead_dx, apply, min_gap=1.0)
    assert out[0, 0] == pytest.approx(1.0) and out[0, 1] == pytest.approx(torch.tan(torch.tensor(0.01)) * 1.0)
    assert float(out[1, 0]) == 0.0  # already inside the gap: it stops (never backs into the follower behind)
    assert torch.equal(out[2], action[2]) and torch.equal(out[3], action[3])  # far enough / not applied


def test_gap_brake_caps_the_speed_where_braking_would_no_longer_stop_at_the_gap():
    import math

    from niva.model.actions import cap_to_gap

    b, dt = 3.0, 0.1
    action = torch.tensor([[1.0, 0.0, 0.0, 0.0]] * 3)  # 10 m/s
    gap = torch.tensor([12.0, 12.0, 200.0])  # 10 m of room behind a standing leader; one far away
    lead_dx = torch.tensor([0.0, 1.0, 0.0])  # standing; driving 10 m/s
    apply = torch.ones(3, dtype=torch.bool)
    out = cap_to_gap(action, gap, lead_dx, apply, min_gap=2.0, brake=b, dt=dt)
    v_safe = -b * dt + math.sqrt((b * dt) ** 2 + 2 * b * 10.0)  # v dt + v^2 / 2b = 10 m: 7.5 m/s
    assert float(out[0, 0]) == pytest.approx(v_safe * dt) and v_safe * dt + v_safe**2 / (2 * b) == pytest.approx(10)
    assert torch.equal(out[1:], action[1:])  # a leader as fast, or far away: nothing to brake for
    assert torch.equal(cap_to_gap(action, gap, lead_dx, apply, min_gap=2.0), action)  # without brake: the last moment
    # stepping it closer: the allowed speed falls smoothly to 0 at the gap, never below the plain cap's behaviour
    gaps = torch.linspace(22.0, 2.0, 21)
    caps = cap_to_gap(torch.tensor([[5.0, 0.0, 0.0, 0.0]]).expand(21, 4), gaps, torch.zeros(21),
                      torch.ones(21, dtype=torch.bool), min_gap=2.0, brake=b, dt=dt)[:, 0]
    assert bool((caps[1:] <= caps[:-1]).all()) and float(caps[-1]) == 0.0


def test_the_sampler_honours_gap_brake():
    model = tiny_model(action_space="kinematic")
    batch = batch_for(model, scenarios(2))
    opts = SamplerOptions(num_rollouts=3, num_steps=12, noise="fresh", safety_gap=1.0)
    plain = ClosedLoopSampler(model, opts).sample(batch, [1, 2])
    crawl = ClosedLoopSampler(model, dataclasses.replace(opts, gap_brake=0.01)).sample(batch, [1, 2])
    kin = (model.kinematic_mask(batch.agent_type) & plain.simulated)[:, None, :, None]

    def path_length(res):
        return float(((res.pose[..., 1:, :2] - res.pose[..., :-1, :2]).norm(dim=-1) * kin).sum())

    # braking at 0.01 m/s^2 allows a crawl behind any leader within 60 m: the same draws cover less ground
    assert path_length(crawl) < 0.95 * path_length(plain)


def test_leader_heading_limit_drops_oncoming_agents_from_the_corridor():
    from niva.data.features import nearest_leader

    # agent 0 at the origin heading +x; agent 1 10 m ahead facing it (oncoming); agent 2 20 m ahead, 0.3 rad off +x
    pose = torch.zeros(1, 3, 1, 4)
    pose[0, 1, 0, 0], pose[0, 1, 0, 3] = 10.0, math.pi
    pose[0, 2, 0, 0], pose[0, 2, 0, 3] = 20.0, 0.3
    valid = torch.ones(1, 3, 1, dtype=torch.bool)
    size = torch.tensor([[[4.0, 2.0, 1.5]] * 3])
    has, gap, j = nearest_leader(pose, valid, size)
    assert bool(has[0, 0, 0]) and int(j[0, 0, 0]) == 1 and float(gap[0, 0, 0]) == pytest.approx(6.0)
    assert bool(has[0, 0, 1]) and int(j[0, 0, 1]) == 0  # the oncoming agent takes agent 0 for its leader
    has, gap, j = nearest_leader(pose, valid, size, max_heading=math.radians(45.0))
    assert int(j[0, 0, 0]) == 2 and float(gap[0, 0, 0]) == pytest.approx(16.0)  # the next one heading its way
    assert not bool(has[0, 0, 1])
    has, _, _ = nearest_leader(pose, valid, size, max_heading=math.radians(10.0))
    assert not bool(has[0, 0, 0])  # 0.3 rad = 17 degrees off


def test_the_sampler_honours_gap_heading():
    model = tiny_model(action_space="kinematic")
    batch = batch_for(model, scenarios(2))
    pose = batch.pose.clone()
    pose[:, 1::2, :, 3] += math.pi  # every other agent turned about: oncoming agents in one another's corridors
    batch = dataclasses.replace(batch, pose=pose)
    # braking at 0.01 m/s^2: a crawl behind every leader, so the leaders the rule sees decide the ground covered
    opts = SamplerOptions(num_rollouts=3, num_steps=12, noise="fresh", safety_gap=1.0, gap_brake=0.01)
    any_heading = ClosedLoopSampler(model, opts).sample(batch, [1, 2])
    same_heading = ClosedLoopSampler(model, dataclasses.replace(opts, gap_heading=90.0)).sample(batch, [1, 2])
    kin = (model.kinematic_mask(batch.agent_type) & any_heading.simulated)[:, None, :, None]

    def path_length(res):
        return float(((res.pose[..., 1:, :2] - res.pose[..., :-1, :2]).norm(dim=-1) * kin).sum())

    assert path_length(same_heading) > 1.05 * path_length(any_heading)


def test_safety_gap_option_never_closes_a_gap_below_the_minimum_more_than_the_free_model():
    from niva.data.features import nearest_leader

    model = tiny_model(action_space="kinematic")
    batch = batch_for(model, scenarios(2))
    opts = SamplerOptions(num_rollouts=3, num_steps=12, noise="fresh")
    free = ClosedLoopSampler(model, opts).sample(batch, [1, 2])
    held = ClosedLoopSampler(model, dataclasses.replace(opts, safety_gap=1.0)).sample(batch, [1, 2])
    B, R, N, T, _ = held.pose.shape
    size = batch.size[:, None].expand(B, R, N, 3).reshape(B * R, N, 3)
    sim = held.simulated[:, None].expand(B, R, N).reshape(B * R, N)
    kin = model.kinematic_mask(batch.agent_type)[:, None].expand(B, R, N).reshape(B * R, N)

    def worst_gap(res):
        has, gap, _ = nearest_leader(res.pose.reshape(B * R, N, T, 4), sim[..., None].expand(-1, -1, T), size)
        keep = has & (kin & sim)[:, None]
        return float(gap[keep].min()) if bool(keep.any()) else float("inf")

    assert worst_gap(held) >= min(worst_gap(free), 1.0) - 0.05


def test_policy_takes_the_checkpoints_sampling_defaults_unless_overridden():
    from niva.sim.niva_policy import NivaPolicy

    model = tiny_model(action_space="kinematic")
    model.cfg = model.cfg.replace(sample_noise="fresh", sample_temperature=0.5, sample_safety_gap=1.5,
                                  sample_rest_speed=0.3)
    p = NivaPolicy(model=model)
    assert (p.options.noise, p.options.noise_scale, p.options.safety_gap) == ("fresh", 0.5, 1.5)
    assert p.options.rest_speed == 0.3 and NivaPolicy(model=model, rest_speed=0.0).options.rest_speed == 0.0
    q = NivaPolicy(model=model, noise="fixed", noise_scale=1.0, safety_gap=0.0, constraints="true")
    got = (q.options.noise, q.options.noise_scale, q.options.safety_gap, q.options.constraints)
    assert got == ("fixed", 1.0, 0.0, True)
    with pytest.raises(ValueError, match="true or false"):
        NivaPolicy(model=model, constraints="maybe")


def test_finetune_steps_run_after_the_schedule(tmp_path):
    from model_fixtures import scenes, tiny_config

    from niva.model.train import lr_factor, train

    cfg = tiny_config(max_steps=3, finetune_steps=2, finetune_candidates=2, finetune_lr=1e-4, eval_every=1000,
                      checkpoint_every=1000, action_space="kinematic")
    res = train(cfg, train_cache=scenes(), out_dir=tmp_path, progress=False, tensorboard=False)
    assert res.steps == 5
    assert lr_factor(3, cfg, 3) == pytest.approx(1e-4 / cfg.lr) and lr_factor(2, cfg, 3) != lr_factor(3, cfg, 3)


def test_every_lever_study_config_is_a_valid_override_of_the_cpu_profile():
    from pathlib import Path

    files = sorted((Path(__file__).resolve().parents[2] / "configs" / "levers").glob("*.yaml"))
    assert len(files) >= 6
    for f in files:
        cfg = NivaConfig.from_overrides("cpu", config_file=f)  # unknown fields and bad values fail here
        assert cfg.max_steps > 0, f


def test_config_overrides_apply_in_order_profile_file_flags(tmp_path):
    from niva.model.config import ConfigError

    f = tmp_path / "c.yaml"
    f.write_text("model: {n_map: 128, d_model: 48}\ntrain: {lr: 0.001}\n")  # n_map 128 is the paper default
    cfg = NivaConfig.from_overrides("cpu", config_file=f, overrides={"lr": 0.005, "action_scale": [1, 2, 3, 4]})
    cpu = NivaConfig.profile("cpu")
    assert (cfg.n_map, cfg.d_model, cfg.lr, cfg.action_scale) == (128, 48, 0.005, (1, 2, 3, 4))
    assert cfg.replace(n_map=cpu.n_map, d_model=cpu.d_model, lr=cpu.lr, action_scale=cpu.action_scale) == cpu
    with pytest.raises(ConfigError, match="unknown NivaConfig field"):
        NivaConfig.from_overrides("cpu", overrides={"n_maps": 3})
    f.write_text("n_maps: 3\n")
    with pytest.raises(ConfigError, match=f"{f}: unknown NivaConfig field"):
        NivaConfig.from_overrides("cpu", config_file=f)


def test_style_free_bits_only_change_the_style_kl_term():
    from model_fixtures import batch_of, scenes, tiny_config

    from niva.model.emission import kl_diag_gaussian_std_normal
    from niva.model.niva import Niva

    torch.manual_seed(0)
    plain = Niva(tiny_config()).eval()
    free = Niva(tiny_config(style_free_bits=5.0)).eval()
    free.load_state_dict(plain.state_dict())
    batch = batch_of(scenes(), plain.cfg)
    loss0, logs0 = plain.loss(batch, sample_style=False)
    loss1, logs1 = free.loss(batch, sample_style=False)
    m, lv = plain.infer_style(batch)
    kl = kl_diag_gaussian_std_normal(m.float(), lv.float())
    agents = (logs0["agents"] > 0)
    assert agents and float(kl.detach().max()) < 5.0  # below the free nats everywhere: the style KL costs nothing
    assert torch.isclose(loss1 - loss0, (5.0 * logs0["agents"] - logs0["kl_b"] * logs0["agents"]) / logs0["steps"],
                         rtol=1e-4, atol=1e-6)
    assert torch.equal(logs0["kl_b"], logs1["kl_b"])  # the logged KL is the true one


def test_fine_tuning_pays_the_plain_style_kl_where_the_free_bits_stop_at_it():
    from model_fixtures import batch_of, scenes, tiny_config

    from niva.model.finetune import finetune_loss
    from niva.model.niva import Niva

    assert NivaConfig().style_free_bits_in_finetune  # default: the free bits apply in both stages, as before
    torch.manual_seed(0)
    both = Niva(tiny_config(style_free_bits=5.0)).eval()
    plain = Niva(tiny_config(style_free_bits=5.0, style_free_bits_in_finetune=False)).eval()
    plain.load_state_dict(both.state_dict())
    batch = batch_of(scenes(), both.cfg)
    runs = []
    for model in (both, plain):
        torch.manual_seed(1)  # the style's reparameterised draw
        runs.append(finetune_loss(model, batch, candidates=4, generator=torch.Generator().manual_seed(0)))
    (loss_b, logs_b), (loss_p, logs_p) = runs
    assert torch.equal(logs_b["kl_b"], logs_p["kl_b"]) and 0 < float(logs_b["kl_b"]) < 5.0  # same rollout, same KL
    assert torch.equal(logs_b["nll"], logs_p["nll"])
    agents, steps = logs_b["agents"], logs_b["steps"]
    # every agent's KL is below the 5 free nats: with them the term costs 5 per agent, without it the KL itself
    assert torch.isclose((loss_b - loss_p) * steps, 5.0 * agents - logs_b["kl_b"] * agents, rtol=1e-4, atol=1e-5)
    # the teacher-forced loss keeps the free bits either way
    torch.manual_seed(1)
    tf_b, _ = both.loss(batch)
    torch.manual_seed(1)
    tf_p, _ = plain.loss(batch)
    assert torch.equal(tf_b, tf_p)


def test_guided_rollouts_drive_with_the_inferred_style_or_one_drawn_from_the_prior():
    from model_fixtures import batch_of, scenes, tiny_config

    from niva.model.finetune import guided_rollout
    from niva.model.niva import Niva

    assert NivaConfig().finetune_style == "inferred"  # default: the log's mean style, as first built
    with pytest.raises(ValueError, match="finetune_style"):
        tiny_config(finetune_style="log")
    torch.manual_seed(0)
    inferred = Niva(tiny_config()).eval()
    prior = Niva(tiny_config(finetune_style="prior")).eval()
    prior.load_state_dict(inferred.state_dict())
    batch = batch_of(scenes(), inferred.cfg)
    styles = {}
    for name, model in (("inferred", inferred), ("prior", prior)):
        real = model.init_cache

        def spy(ctx, pose, valid, z, b, _real=real, _name=name, **kw):
            styles[_name] = b.clone()
            return _real(ctx, pose, valid, z, b, **kw)

        model.init_cache = spy
        guided_rollout(model, batch, candidates=4, generator=torch.Generator().manual_seed(0))
    mean, _ = inferred.infer_style(batch)
    assert torch.equal(styles["inferred"], mean)
    drawn = styles["prior"]
    assert drawn.shape == mean.shape and not torch.allclose(drawn, mean)
    assert abs(float(drawn.std()) - 1.0) < 0.3 and abs(float(drawn.mean())) < 0.3  # a standard-normal draw
    # the draw is the generator's: the same seed draws the same styles
    guided_rollout(prior, batch, candidates=4, generator=torch.Generator().manual_seed(0))
    assert torch.equal(styles["prior"], drawn)


def test_dead_intentions_restart_as_copies_of_the_busiest_one():
    from model_fixtures import batch_of, scenes, tiny_config

    from niva.model.niva import Niva

    torch.manual_seed(0)
    model = Niva(tiny_config(intention_prior="conditional", intention_reset_every=10, num_intentions=6))
    model.train()
    model.loss(batch_of(scenes(), model.cfg))  # the E-step counts its assignments in training
    assert float(model.intention_usage.sum()) > 0
    model.intention_usage.copy_(torch.tensor([0.0, 1.0, 90.0, 0.0, 0.0, 9.0]))
    before = model.intention.weight.detach().clone()
    dead = model.reset_dead_intentions(torch.Generator().manual_seed(0))
    assert dead == [0, 1, 3, 4]
    w = model.intention.weight.detach()
    assert torch.equal(w[[2, 5]], before[[2, 5]])  # the used codes are kept
    for k in dead:
        assert not torch.equal(w[k], w[2])
        assert (w[k] - w[2]).norm() < 0.5 * (before[k] - before[2]).norm()  # near the busiest code now
        assert torch.equal(model.intention_cond.mlp.fc2.weight[k], model.intention_cond.mlp.fc2.weight[2])
    assert float(model.intention_usage.sum()) == 0
    assert model.reset_dead_intentions() == []  # nothing counted since: nothing to restart


def test_dead_intention_restarts_run_inside_training(tmp_path):
    from model_fixtures import scenes, tiny_config

    from niva.model.train import train

    cfg = tiny_config(max_steps=4, intention_reset_every=2, style_free_bits=1.0, eval_every=1000,
                      checkpoint_every=1000)
    res = train(cfg, train_cache=scenes(), out_dir=tmp_path, progress=False, tensorboard=False)
    assert res.steps == 4


def test_rest_rule_holds_standing_pedestrians_and_nothing_else():
    from niva.data.scenario import AgentType

    model = tiny_model(action_space="kinematic")
    batch = batch_for(model, scenarios(2))
    types = batch.agent_type.clone()
    types[:, 0] = AgentType.PEDESTRIAN  # one pedestrian per scene, the rest as generated
    batch = dataclasses.replace(batch, agent_type=types)
    opts = SamplerOptions(num_rollouts=2, num_steps=6, noise="fresh")
    free = ClosedLoopSampler(model, opts).sample(batch, [0, 1])
    # a threshold no expected step reaches: every simulated pedestrian stands where it stood at "now"
    held = ClosedLoopSampler(model, dataclasses.replace(opts, rest_speed=1e3)).sample(batch, [0, 1])
    B, R, N, T, _ = held.pose.shape
    now = batch.pose[:, None, :, batch.current_index[0]].expand(B, R, N, 4)
    moved = (held.pose - now[:, :, :, None]).abs().amax(dim=(-1, -2))  # [B, R, N]
    free_moved = (free.pose - now[:, :, :, None]).abs().amax(dim=(-1, -2))
    ped = ((types == AgentType.PEDESTRIAN) & held.simulated)[:, None].expand(B, R, N)
    others = ((types != AgentType.PEDESTRIAN) & held.simulated)[:, None].expand(B, R, N)
    assert bool(ped.any()) and bool(others.any())
    assert float(moved[ped].max()) == 0.0 and float(free_moved[ped].max()) > 0.0
    assert bool((moved[others] > 0).all())  # vehicles and cyclists are never held
    # off (the default): the sampler is the model alone
    assert SamplerOptions().rest_speed == 0.0


def test_lane_graph_labels_set_the_posterior_of_labelled_agents_only():
    from niva.model.finetune import guided_rollout

    assert NivaConfig().intention_labels == "none"  # the paper's unsupervised E-step
    with pytest.raises(ValueError, match="intention_labels"):
        NivaConfig(intention_labels="truth")
    with pytest.raises(ValueError, match="num_intentions >= 6"):
        NivaConfig(intention_labels="lane_graph", num_intentions=3)
    model = tiny_model(num_intentions=6, intention_prior="conditional", intention_labels="lane_graph")
    plain = tiny_model(num_intentions=6, intention_prior="conditional")
    plain.load_state_dict(model.state_dict())
    batch = batch_for(model, scenarios(2))
    B, N = batch.agent_mask.shape
    labels = torch.full((B, N), -1, dtype=torch.long)
    labels[0, 0], labels[1, 1] = 4, 2
    labelled = dataclasses.replace(batch, intention_label=labels)
    q = model.infer_intention(batch)  # the E-step alone: a batch without labels
    post = model.labelled_posterior(labelled, q)
    torch.testing.assert_close(model.infer_intention(labelled), post)  # inference forms q(z) as training does
    assert post[0, 0].tolist() == [0, 0, 0, 0, 1, 0] and post[1, 1].tolist() == [0, 0, 1, 0, 0, 0]
    other = labels < 0
    torch.testing.assert_close(post[other], q[other])  # the E-step's for the unlabelled
    torch.testing.assert_close(plain.labelled_posterior(labelled, q), q)  # "none" ignores labels
    torch.testing.assert_close(model.labelled_posterior(batch, q), q)  # a batch without labels (validation)
    # the loss: KL(one-hot || p) = -log p(label) for a labelled agent, so the labels change kl_z and train the prior
    with torch.no_grad():
        model.intention_cond.mlp.fc2.weight.normal_(0.0, 1.0)  # break the uniform start
    q = model.infer_intention(batch)
    post = model.labelled_posterior(labelled, q)
    log_p = model.intention_log_prior(labelled)
    _, agents = model.intention_log_likelihood(labelled)
    assert agents[0, 0] and agents[1, 1]
    kl = (post * (post.clamp(min=1e-12).log() - log_p)).sum(-1)
    torch.testing.assert_close(kl[0, 0], -log_p[0, 0, 4])
    _, logs_lab = model.loss(labelled, sample_style=False)
    torch.testing.assert_close(logs_lab["kl_z"], kl[agents].mean(), atol=1e-4, rtol=1e-4)
    _, logs_plain = model.loss(batch, sample_style=False)
    assert float(logs_plain["kl_z"]) != pytest.approx(float(logs_lab["kl_z"]))
    # the guided rollouts of fine-tuning drive a labelled agent with its label's code
    seen = {}
    real = model.init_cache

    def spy(ctx, pose, valid, z, b, **kw):
        seen["z"] = z.clone()
        return real(ctx, pose, valid, z, b, **kw)

    model.init_cache = spy
    guided_rollout(model, labelled, candidates=2, generator=torch.Generator().manual_seed(0))
    assert int(seen["z"][0, 0]) == 4 and int(seen["z"][1, 1]) == 2
    torch.testing.assert_close(seen["z"][other], q.argmax(-1)[other])


def test_training_with_lane_graph_labels_feeds_them_to_the_loss(tmp_path, monkeypatch):
    from synth_fixtures import tiny_scenario

    from niva.data.scenario import scenario_from_proto
    from niva.model.niva import Niva
    from niva.model.train import train

    arrs = [scenario_from_proto(tiny_scenario(i, seed=3, split="training")[0]) for i in range(2)]
    seen = []
    real = Niva.labelled_posterior

    def spy(self, batch, q_z):
        seen.append(batch.intention_label)
        return real(self, batch, q_z)

    monkeypatch.setattr(Niva, "labelled_posterior", spy)
    cfg = NivaConfig.profile("tiny").replace(max_steps=2, num_intentions=6, intention_labels="lane_graph",
                                             finetune_steps=1, eval_every=1000, checkpoint_every=1000)
    assert train(cfg, train_cache=arrs, out_dir=tmp_path, progress=False, tensorboard=False).steps == 3
    labelled = [x for x in seen if x is not None]
    assert len(labelled) >= 3 and all((x >= 0).any() for x in labelled)  # pretraining and fine-tuning batches


def test_red_light_rule_stops_vehicles_before_a_red_line_they_can_stop_at():
    from niva.data.features import STOP_STATES

    model = tiny_model(action_space="kinematic")
    batch = batch_for(model, scenarios(2))
    now = int(batch.current_index[0])
    B, N = batch.agent_mask.shape
    line_x = batch.pose[:, 0, now, 0] + 20.0  # a red stop line 20 m ahead of agent 0, in its lane (y = 0)
    sig_pose = torch.zeros(B, 1, 3)
    sig_pose[:, 0, 0] = line_x
    sig_pose[:, 0, 1] = batch.pose[:, 0, now, 1]
    T = batch.sig_state.shape[1]
    batch = dataclasses.replace(batch, sig_pose=sig_pose, sig_state=torch.full((B, T, 1), STOP_STATES[1]),
                                sig_valid=torch.ones(B, T, 1, dtype=torch.bool))
    opts = SamplerOptions(num_rollouts=4, num_steps=40, noise="fresh")
    free = ClosedLoopSampler(model, opts).sample(batch, [1, 2])
    ruled = ClosedLoopSampler(model, dataclasses.replace(opts, red_light_brake=3.0)).sample(batch, [1, 2])
    front = 0.5 * batch.size[:, 0, 0][:, None, None]  # agent 0's half length [B,1,1]

    def overshoot(res):  # how far agent 0's front bumper gets past the line, in the rollouts that keep to its lane
        path = res.pose[:, :, 0]  # [B, R, T, 4]
        in_lane = ((path[..., 1] - sig_pose[:, None, None, 0, 1]).abs().amax(-1) < 2.5) & \
            (path[..., 3].abs().amax(-1) < 0.7)
        over = (path[..., 0] + front - line_x[:, None, None]).amax(-1)
        return over[in_lane]

    assert float(overshoot(free).max()) > 1.0  # the model alone drives over it
    kept = overshoot(ruled)
    assert len(kept) >= 3 and float(kept.max()) <= 1e-2  # with the rule every rollout in the lane stops before it
