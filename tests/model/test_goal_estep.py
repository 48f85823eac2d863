"""The goal lever (``estep_goal_weight``, ``niva.model.goals``): the goal encoding, its density, the anchors, an
E-step that follows the goal, a goal head the loss trains and a training run that anchors once; off, the paper's
model draws exactly as before and hashes as before."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from model_fixtures import batch_of, scenes, tiny_config

from niva.model.config import ConfigError, NivaConfig
from niva.model.goals import (
    END_SPEED_SCALE,
    GOAL_DIM,
    GOAL_SCALE,
    goal_components,
    goal_dim,
    goal_head_outputs,
    goal_log_likelihood,
    goal_target,
    kmeans_anchors,
)
from niva.model.niva import Niva
from niva.model.provenance import config_fingerprint


def _poses(end_xy, end_heading, start_heading=math.pi / 2, steps=20):
    """[1, 1, T, 4]: an agent at (1, 2) heading ``start_heading`` from step 0 to 10, then straight to ``end_xy``."""
    pose = torch.zeros(1, 1, steps, 4)
    pose[..., 0], pose[..., 1], pose[..., 3] = 1.0, 2.0, start_heading
    pose[0, 0, -1] = torch.tensor([end_xy[0], end_xy[1], 0.0, end_heading])
    return pose


def test_goal_is_the_end_pose_in_the_agent_frame_at_now():
    # heading north from (1, 2): 30 m north and 4 m west is 30 m along and 4 m to the left, turned by +0.5 rad
    pose = _poses((-3.0, 32.0), math.pi / 2 + 0.5)
    valid = torch.ones(1, 1, 20, dtype=torch.bool)
    goal, ok = goal_target(pose, valid, torch.tensor([[10]]), torch.tensor([10]))
    want = torch.tensor([30.0 / GOAL_SCALE[0], 4.0 / GOAL_SCALE[1], 0.5 / GOAL_SCALE[2]])
    torch.testing.assert_close(goal[0, 0], want, atol=1e-5, rtol=0)
    assert bool(ok.all())
    # the heading change wraps: a turn of -0.2 rad across the +-pi seam is -0.2, not 2 pi - 0.2
    across = _poses((1.0, 2.0), -math.pi + 0.1, start_heading=math.pi - 0.1)
    g, _ = goal_target(across, valid, torch.tensor([[10]]), torch.tensor([10]))
    torch.testing.assert_close(g[0, 0, 2] * GOAL_SCALE[2], torch.tensor(0.2), atol=1e-5, rtol=0)
    # no goal: gone at the last step, not seen at "now", or a scene with no future
    for bad_valid, now in ((valid.clone().index_fill_(2, torch.tensor([19]), False), 10),
                           (valid.clone().index_fill_(2, torch.tensor([10]), False), 10), (valid, 19)):
        g, ok = goal_target(pose, bad_valid, torch.tensor([[10]]), torch.tensor([now]))
        assert not bool(ok.any()) and bool((g == 0).all())


def test_goal_density_is_the_diagonal_gaussian():
    torch.manual_seed(0)
    goal = torch.randn(2, 3, GOAL_DIM)
    out = torch.randn(2, 3, goal_head_outputs(4, "free"))
    ll = goal_log_likelihood(goal, *goal_components(out))
    mean, log_var = out.reshape(2, 3, 4, 2, GOAL_DIM).unbind(3)
    want = torch.distributions.Normal(mean, (0.5 * log_var).exp()).log_prob(goal[:, :, None]).sum(-1)
    torch.testing.assert_close(ll, want)


def test_anchored_means_are_one_displacement_per_intention_plus_a_shared_offset():
    torch.manual_seed(0)
    anchors = torch.tensor([[0.0, 0.0, 0.0], [1.0, 2.0, 3.0]])
    out = torch.randn(2, 3, goal_head_outputs(2, "anchored"))
    assert out.shape[-1] == 3 * GOAL_DIM  # one offset + two log-variances
    mean, log_var = goal_components(out, anchors)
    torch.testing.assert_close(mean[:, :, 0], out[..., :GOAL_DIM])
    torch.testing.assert_close(mean[:, :, 1] - mean[:, :, 0], anchors[1].expand(2, 3, GOAL_DIM))
    torch.testing.assert_close(log_var, out[..., GOAL_DIM:].reshape(2, 3, 2, GOAL_DIM))
    with pytest.raises(ValueError, match="goal_means"):
        goal_head_outputs(2, "tied")
    with pytest.raises(ConfigError, match="goal_means"):
        tiny_config(goal_means="tied")


def test_kmeans_anchors_find_separated_clusters():
    gen = torch.Generator().manual_seed(0)
    centres = torch.tensor([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [0.0, -3.0, 2.0]])
    goals = torch.cat([c + 0.05 * torch.randn(30, 3, generator=gen) for c in centres])
    anchors = kmeans_anchors(goals, 3)
    nearest = torch.cdist(centres, anchors).min(dim=1).values
    assert bool((nearest < 0.05).all())  # one anchor on every cluster
    assert torch.equal(anchors, kmeans_anchors(goals, 3))  # deterministic
    assert kmeans_anchors(goals[:1], 3).shape == (3, 3)  # fewer goals than anchors: still K rows


def _goal_model(**changes) -> Niva:
    torch.manual_seed(0)
    return Niva(tiny_config(**{"estep_goal_weight": 1.0, "num_intentions": 3, **changes}))


def test_the_estep_follows_the_goal_and_the_loss_trains_the_head():
    model = _goal_model(estep_goal_weight=1e4)  # so large that the goal alone decides
    batch = batch_of(scenes(), model.cfg)
    assert model.anchor_goals([batch]) > 0 and bool(model.goal_anchored)
    _, has_goal = model.goal_log_likelihood(batch)
    goal, _ = goal_target(batch.pose, batch.valid, model._prior_index(batch), batch.current_index)
    K = model.cfg.num_intentions
    with torch.no_grad():  # every agent gets the same K unit Gaussians around three distinct points
        fc2 = model.goal_head.mlp.fc2
        fc2.weight.zero_()
        anchors = torch.stack([goal[has_goal][0], goal[has_goal][0] + 5.0, goal[has_goal][0] - 5.0])
        fc2.bias.view(K, 2, GOAL_DIM)[:, 0] = anchors
        fc2.bias.view(K, 2, GOAL_DIM)[:, 1] = 0.0
    q = model.infer_intention(batch)
    nearest = torch.cdist(goal[has_goal], anchors).argmin(-1)
    assert torch.equal(q[has_goal].argmax(-1), nearest)
    # the M-step: a gradient into the goal head from the assigned intention's goal
    model.train()
    loss, logs = model.loss(batch)
    loss.backward()
    assert float(model.goal_head.mlp.fc2.bias.grad.abs().sum()) > 0
    assert float(logs["goal_agents"]) == float(has_goal.sum()) and math.isfinite(float(logs["goal_nll"]))


def test_both_heads_read_one_map_search(monkeypatch):
    """The conditional prior and the goal head share ``map_query``: the loss and the E-step search the map once
    for them, and a shared query gives what each head computes alone."""
    model = _goal_model(intention_prior="conditional", estep_use_prior=True)
    model.eval()
    batch = batch_of(scenes(), model.cfg)
    query = model.map_query(batch)
    torch.testing.assert_close(model.intention_log_prior(batch, query=query), model.intention_log_prior(batch))
    torch.testing.assert_close(model.goal_log_likelihood(batch, query=query)[0], model.goal_log_likelihood(batch)[0])
    calls = []
    real = Niva.map_query
    monkeypatch.setattr(Niva, "map_query", lambda self, *a, **k: calls.append(1) or real(self, *a, **k))
    model.loss(batch)
    assert len(calls) == 1
    calls.clear()
    model.infer_intention(batch)
    assert len(calls) == 1


def test_the_open_loop_intention_likelihood_is_what_the_estep_softmaxes():
    model = _goal_model(estep_goal_weight=0.0, estep_use_prior=False)
    batch = batch_of(scenes(), model.cfg)
    ll, seen = model.intention_log_likelihood(batch)
    assert ll.shape == (*batch.agent_mask.shape, model.cfg.num_intentions) and bool(seen.any())
    torch.testing.assert_close(torch.softmax(ll, -1)[seen], model.infer_intention(batch)[seen])


def test_the_likelihood_weight_scales_the_open_loop_term_and_zero_leaves_prior_and_goal():
    assert NivaConfig().estep_likelihood_weight == 1.0  # the spec's E-step
    with pytest.raises(ConfigError, match="estep_likelihood_weight"):
        NivaConfig(estep_likelihood_weight=-1.0)
    with pytest.raises(ConfigError, match="nothing to read"):
        NivaConfig(estep_likelihood_weight=0.0)
    model = _goal_model(intention_prior="conditional", estep_use_prior=True, estep_goal_weight=2.0)
    model.eval()
    batch = batch_of(scenes(), model.cfg)
    ll, seen = model.intention_log_likelihood(batch)
    g_ll, has_goal = model.goal_log_likelihood(batch)
    goal_term = 2.0 * torch.where(has_goal[..., None], g_ll, 0.0)
    log_p = model.intention_log_prior(batch)
    for weight in (0.0, 0.5):
        model.cfg = model.cfg.replace(estep_likelihood_weight=weight)
        want = torch.softmax(weight * ll + log_p + goal_term, -1)
        torch.testing.assert_close(model.infer_intention(batch)[seen], want[seen], atol=1e-5, rtol=1e-4)
    # weight 0: the logged steps between "now" and the end pose no longer count (only the end pose, by the goal)
    model.cfg = model.cfg.replace(estep_likelihood_weight=0.0)
    poisoned = dataclasses.replace(batch, pose=batch.pose.clone())
    poisoned.pose[:, :, 12:-1, :2] += 3.0
    now = batch.valid[:, :, 10] & batch.agent_mask
    torch.testing.assert_close(model.infer_intention(poisoned)[now], model.infer_intention(batch)[now])
    model.cfg = model.cfg.replace(estep_likelihood_weight=1.0)
    assert not torch.allclose(model.infer_intention(poisoned)[now], model.infer_intention(batch)[now])


def test_restarted_intentions_copy_the_goal_component_a_little_off():
    model = _goal_model(intention_reset_every=10)
    model.intention_usage.copy_(torch.tensor([0.0, 95.0, 5.0]))
    fc2, width = model.goal_head.mlp.fc2, 2 * GOAL_DIM
    assert model.reset_dead_intentions(torch.Generator().manual_seed(0)) == [0, 2]
    for k in (0, 2):
        assert torch.equal(fc2.weight[k * width:(k + 1) * width], fc2.weight[width:2 * width])
        off = (fc2.bias[k * width:k * width + GOAL_DIM] - fc2.bias[width:width + GOAL_DIM]).detach()
        assert 0 < float(off.abs().max()) < 1.0
        assert torch.equal(fc2.bias[k * width + GOAL_DIM:(k + 1) * width], fc2.bias[width + GOAL_DIM:2 * width])


def test_anchored_goals_start_at_kmeans_restart_off_the_source_and_lead_the_estep():
    model = _goal_model(goal_means="anchored", estep_goal_weight=1e4)
    batch = batch_of(scenes(), model.cfg)
    assert model.anchor_goals([batch]) > 0
    goal, has_goal = goal_target(batch.pose, batch.valid, model._prior_index(batch), batch.current_index)
    has_goal = has_goal & batch.agent_mask
    torch.testing.assert_close(model.goal_anchor.detach(), kmeans_anchors(goal[has_goal], model.cfg.num_intentions))
    with torch.no_grad():  # no context offset, unit variances: the nearest anchor wins the E-step
        model.goal_head.mlp.fc2.weight.zero_()
        model.goal_head.mlp.fc2.bias.zero_()
    nearest = torch.cdist(goal[has_goal], model.goal_anchor.detach()).argmin(-1)
    assert torch.equal(model.infer_intention(batch)[has_goal].argmax(-1), nearest)
    model.train()
    loss, _ = model.loss(batch)
    loss.backward()
    assert float(model.goal_anchor.grad.abs().sum()) > 0  # the M-step moves the anchors
    model.intention_usage.copy_(torch.tensor([0.0, 95.0, 5.0]))
    before = model.goal_anchor.detach().clone()
    assert model.reset_dead_intentions(torch.Generator().manual_seed(0)) == [0, 2]
    for k in (0, 2):
        off = (model.goal_anchor[k] - before[1]).detach()
        assert 0 < float(off.abs().max()) < 1.0
    assert "goal_means" not in NivaConfig.profile("cpu").hashed_fields()
    assert NivaConfig.profile("cpu").replace(goal_means="anchored").hashed_fields()["goal_means"] == "anchored"


def test_training_anchors_once_and_a_resume_keeps_the_anchors(tmp_path):
    from niva.model.train import train

    cfg = tiny_config(estep_goal_weight=1.0, max_steps=3, checkpoint_every=3, eval_every=1000)
    train(cfg, train_cache=scenes() * 2, out_dir=tmp_path, progress=False, tensorboard=False)
    state = torch.load(tmp_path / "last.pt", weights_only=False)["model"]
    assert bool(state["goal_anchored"])
    more = train(cfg.replace(max_steps=4), train_cache=scenes() * 2, out_dir=tmp_path, progress=False,
                 tensorboard=False, resume=True)
    assert more.steps == 4
    assert bool(torch.load(tmp_path / "last.pt", weights_only=False)["model"]["goal_anchored"])


def test_off_the_paper_model_draws_and_hashes_as_before():
    torch.manual_seed(0)
    paper = Niva(tiny_config())
    assert paper.goal_head is None and "goal_anchored" not in paper.state_dict()
    goal = _goal_model(num_intentions=tiny_config().num_intentions)
    mine = dict(goal.named_parameters())
    for name, p in paper.named_parameters():  # the goal head is built last: every other parameter draws the same
        assert torch.equal(p, mine[name]), name
    cfg = NivaConfig.profile("cpu").replace(estep_goal_weight=0.0, intention_labels="none",
                                            estep_likelihood_weight=1.0)  # the profile before the labels
    assert "estep_goal_weight" not in cfg.hashed_fields()
    at_default = ("estep_goal_weight", "goal_means", "sample_noise_rho", "sample_road_guard_pivot",
                  "sample_centre_line_guard", "speed_limit_features",
                  "style_free_bits_in_finetune", "finetune_style",
                  "sample_lane_keep_dead_zone", "intention_labels",
                  "estep_likelihood_weight", "goal_end_speed")  # at their defaults in the profile
    assert cfg.hashed_fields() == {k: v for k, v in cfg.to_dict().items() if k not in at_default}
    on = dataclasses.replace(cfg, estep_goal_weight=2.0)
    assert on.hashed_fields()["estep_goal_weight"] == 2.0
    assert config_fingerprint(on) != config_fingerprint(cfg)


def test_the_end_speed_is_the_last_step_over_dt_and_needs_that_step():
    """``goal_end_speed``: a fourth goal number, the speed of the last step (/ END_SPEED_SCALE), valid only where
    the step before the last is; the first three are the plain goal's."""
    pose = _poses((5.0, 32.0), math.pi / 2 + 0.5)
    pose[0, 0, -2] = torch.tensor([5.0, 31.2, 0.0, math.pi / 2 + 0.5])  # 0.8 m in the last 0.1 s: 8 m/s
    valid = torch.ones(1, 1, 20, dtype=torch.bool)
    plain, _ = goal_target(pose, valid, torch.tensor([[10]]), torch.tensor([10]))
    goal, ok = goal_target(pose, valid, torch.tensor([[10]]), torch.tensor([10]), end_speed=True, dt=0.1)
    assert goal.shape[-1] == goal_dim(True) == GOAL_DIM + 1 and bool(ok.all())
    torch.testing.assert_close(goal[..., :GOAL_DIM], plain)
    torch.testing.assert_close(goal[0, 0, -1] * END_SPEED_SCALE, torch.tensor(8.0), atol=1e-4, rtol=0)
    valid[0, 0, -2] = False
    _, ok = goal_target(pose, valid, torch.tensor([[10]]), torch.tensor([10]), end_speed=True)
    assert not bool(ok.any())


def test_the_end_speed_goal_tells_a_stop_from_a_slow_straight_drive():
    """Two agents end at the same place, one standing, one still at 8 m/s: the plain goal cannot tell them
    apart, the end-speed goal puts each in its own component."""
    pose = torch.cat([_poses((1.0, 22.0), math.pi / 2)] * 2, dim=1)
    pose[0, 0, -2] = pose[0, 0, -1]  # standing at the end
    pose[0, 1, -2] = pose[0, 1, -1] - torch.tensor([0.0, 0.8, 0.0, 0.0])  # 8 m/s at the end
    valid = torch.ones(1, 2, 20, dtype=torch.bool)
    index, now = torch.tensor([[10, 10]]), torch.tensor([10])
    plain, _ = goal_target(pose, valid, index, now)
    goal, _ = goal_target(pose, valid, index, now, end_speed=True)
    torch.testing.assert_close(plain[0, 0], plain[0, 1])
    stop, go = goal[0, 0].clone(), goal[0, 1].clone()
    mean = torch.stack([stop, go])[None, None].expand(1, 2, 2, 4)
    ll = goal_log_likelihood(goal, mean, torch.full((1, 2, 2, 4), -4.0))
    assert ll[0].argmax(-1).tolist() == [0, 1]


def test_a_model_with_the_end_speed_goal_trains_anchors_and_restarts():
    """The head emits 2 x 4 numbers per intention (free) or 4 + K x 4 (anchored); anchoring, the E-step, the loss
    and a dead-code restart all run on the four-number goal, and the field hashes only when on."""
    for means in ("free", "anchored"):
        model = _goal_model(goal_end_speed=True, goal_means=means)
        K = model.cfg.num_intentions
        assert model.goal_head.mlp.fc2.out_features == goal_head_outputs(K, means, 4)
        batch = batch_of(scenes(), model.cfg)
        assert model.anchor_goals([batch]) > 0
        ll, ok = model.goal_log_likelihood(batch)
        assert ll.shape[-1] == K and bool(ok.any()) and bool(torch.isfinite(ll[ok]).all())
        model.train()
        loss, _ = model.loss(batch)
        loss.backward()
        assert math.isfinite(float(loss.detach()))
        model.intention_usage.zero_()
        model.intention_usage[0] = 100.0
        assert model.reset_dead_intentions(torch.Generator().manual_seed(0))  # codes 1.. restart from code 0
    off, on = tiny_config(estep_goal_weight=1.0), tiny_config(estep_goal_weight=1.0, goal_end_speed=True)
    assert "goal_end_speed" not in off.hashed_fields() and config_fingerprint(off) != config_fingerprint(on)
