"""Behaviour of the NIVA network: causality, rotation/translation equivariance, cached = re-encoded stepping,
adaLN-Zero identity at init, the E-step on a constructed case, neighbour counts at run time."""

from __future__ import annotations

import math

import pytest
import torch
from model_fixtures import batch_of, latents, randomise_gates, scenes, tiny_config, transform_scene

from niva.model.actions import actions_to_world, integrate_actions, world_to_actions
from niva.model.niva import Niva


@pytest.fixture(scope="module")
def setup():
    torch.manual_seed(0)
    cfg = tiny_config()
    model = Niva(cfg).eval()
    randomise_gates(model)
    arrays = scenes()
    return cfg, model, arrays, batch_of(arrays, cfg)


def test_actions_roundtrip():
    g = torch.Generator().manual_seed(1)
    start = torch.tensor([3.0, -2.0, 0.5, 2.9])
    acts = torch.randn(20, 4, generator=g) * torch.tensor([1.0, 0.1, 0.01, 0.2])
    poses = integrate_actions(start, acts)
    back, ok = world_to_actions(torch.cat([start[None], poses]))
    assert ok[1:].all() and not ok[0]
    assert torch.allclose(back[1:], acts, atol=1e-5)
    assert torch.allclose(actions_to_world(start, acts[0]), poses[0])


def test_causal(setup):
    cfg, model, _, batch = setup
    z, b = latents(model, batch)
    with torch.no_grad():
        ref = model.predict(batch, z, b)
        t = 40
        moved = batch.pose.clone()
        moved[:, :, t, :2] += torch.tensor([0.7, -0.4])
        moved[:, :, t, 3] += 0.3
        out = model.predict(batch.__class__(**{**batch.__dict__, "pose": moved}), z, b)
    for name in ("mu", "var", "mu_hat", "var_hat"):
        a, c = getattr(ref, name), getattr(out, name)
        assert torch.allclose(a[:, :, :t], c[:, :, :t], atol=1e-6), name
        assert not torch.allclose(a[:, :, t], c[:, :, t], atol=1e-4), name  # and step t itself does change


def test_equivariant_to_global_rotation_translation(setup):
    cfg, model, arrays, batch = setup
    z, b = latents(model, batch)
    moved = batch_of([transform_scene(a, 1.1, (250.0, -80.0)) for a in arrays], cfg)
    with torch.no_grad():
        ref = model.predict(batch, z, b)
        out = model.predict(moved, z, b)
        q_ref, q_out = model.infer_style(batch), model.infer_style(moved)
    valid = batch.valid
    err = (ref.mu[valid] - out.mu[valid]).abs().max()
    for name in ("mu", "var", "mu_hat"):
        a, c = getattr(ref, name)[valid], getattr(out, name)[valid]
        assert torch.allclose(a, c, atol=1e-3, rtol=1e-3), (name, (a - c).abs().max())  # float32 world coords
    assert torch.allclose(q_ref[0], q_out[0], atol=1e-3)
    # not vacuous: rotating the agents but not the map does change the predictions
    half = [transform_scene(a, 1.1, (250.0, -80.0)).replace(map=a.map, signals=a.signals) for a in arrays]
    with torch.no_grad():
        other = model.predict(batch_of(half, cfg), z, b)
    assert (ref.mu[valid] - other.mu[valid]).abs().max() > 20 * err


def test_cached_stepping_equals_reencoding(setup):
    cfg, model, _, batch = setup
    z, b = latents(model, batch, seed=3)
    with torch.no_grad():
        full = model.predict(batch, z, b)
        ctx = model.encode_context(batch)
        th = cfg.num_history
        pred, cache = model.init_cache(ctx, batch.pose[:, :, :th], batch.valid[:, :, :th], z, b)
        for t in range(th - 1, batch.pose.shape[2]):
            if t > th - 1:
                pred, cache = model.step(cache, batch.pose[:, :, t], batch.valid[:, :, t])
            ok = batch.valid[:, :, t]
            for name in ("mu", "var", "mu_hat", "var_hat"):
                a, c = getattr(full, name)[:, :, t][ok], getattr(pred, name)[ok]
                assert torch.allclose(a, c, atol=1e-5, rtol=1e-4), (t, name, (a - c).abs().max())
    assert cache.layer_keys[0].shape[2] == cfg.temporal_window  # the cache holds one window, not the whole past


def test_closed_loop_is_identity_at_init():
    cfg = tiny_config()
    model = Niva(cfg).eval()
    batch = batch_of(scenes(), cfg)
    z, b = latents(model, batch)
    with torch.no_grad():
        p = model.predict(batch, z, b)
    assert torch.equal(p.mu, p.mu_hat) and torch.allclose(p.var, p.var_hat)
    randomise_gates(model)
    with torch.no_grad():
        p = model.predict(batch, z, b)
    assert not torch.allclose(p.mu, p.mu_hat)


def test_neighbour_counts_are_run_time_arguments(setup):
    cfg, model, _, batch = setup
    z, b = latents(model, batch)
    with torch.no_grad():
        a = model.predict(batch, z, b, n_map=2, n_agent=1)
        c = model.predict(batch, z, b, n_map=cfg.n_map, n_agent=cfg.n_agent)
    ok = batch.valid
    assert not torch.allclose(a.mu[ok], c.mu[ok])
    assert torch.equal(a.mu_hat, c.mu_hat)  # the open-loop prior does not look at neighbours


def test_estep_picks_the_intention_that_explains_the_future():
    """Constructed model: tokens are zero, temporal blocks are identity, so mu_hat = LN(z_k); intention 0 predicts
    dx = +1 m/step, intention 1 dx = -1, intention 2 dx = 0. A car at 10 m/s must get k = 0, a parked one k = 2."""
    cfg = tiny_config(num_intentions=3, d_model=32, dropout=0.0)
    model = Niva(cfg).eval()
    D = cfg.d_model
    with torch.no_grad():
        for p in model.agent_encoder.mlp.fc2.parameters():
            p.zero_()
        for blk in model.temporal:
            for p in (*blk.attn.out.parameters(), *blk.mlp.fc2.parameters()):
                p.zero_()
        cb = torch.zeros(3, D)
        cb[0, 0], cb[0, 1] = 1.0, -1.0
        cb[1, 0], cb[1, 1] = -1.0, 1.0
        cb[2, 2], cb[2, 3] = 1.0, -1.0
        model.intention.weight.copy_(cb)
        model.head_mu_hat.weight.copy_(torch.eye(D))
        model.head_mu_hat.bias.zero_()
        model.head_logvar_hat.weight.zero_()
        model.head_logvar_hat.bias.fill_(math.log(1e-2))
        model.emission.A.weight.zero_()
        model.emission.A.weight[0, 0] = 1.0 / math.sqrt(D / 2)  # LN(z_0)[0] = sqrt(D/2) -> dx = 1
        model.emission.A.bias.zero_()
    import numpy as np
    from scenario_builder import make_track
    from waymo_open_dataset.protos import scenario_pb2

    from niva.data.scenario import scenario_from_proto

    sc = scenario_pb2.Scenario(scenario_id="e0000000000000001", current_time_index=10, sdc_track_index=0)
    sc.timestamps_seconds.extend([round(t * 0.1, 6) for t in range(91)])
    sc.tracks.append(make_track(1, 1, 91, range(91), 0.0, 0.0, speed=10.0, heading=0.4))
    sc.tracks.append(make_track(2, 1, 91, range(91), 30.0, 5.0, speed=0.0, heading=-1.0))
    arr = scenario_from_proto(sc)
    # make_track adds dz = 0.01 m per step; that is the same for every intention
    batch = batch_of([arr], cfg)
    q = model.infer_intention(batch)
    assert q.shape == (1, 2, 3)
    assert q[0, 0].argmax() == 0 and q[0, 0, 0] > 0.99
    assert q[0, 1].argmax() == 2 and q[0, 1, 2] > 0.99
    assert np.allclose(q.sum(-1).numpy(), 1.0)


def test_traffic_signals_reach_the_closed_loop(setup):
    """Signal tokens are map elements at their step: flipping the light state changes the closed-loop output
    at the steps where the signal is valid, never the open-loop prior, and not the steps before it appears."""
    cfg, model, _, batch = setup
    assert batch.sig_valid[0].any()
    z, b = latents(model, batch)
    flipped = batch.sig_state.clone()
    flipped[batch.sig_valid] = 4 - (flipped[batch.sig_valid] % 3)  # some other state everywhere it is given
    other = batch.__class__(**{**batch.__dict__, "sig_state": flipped})
    with torch.no_grad():
        ref, out = model.predict(batch, z, b), model.predict(other, z, b)
    assert torch.equal(ref.mu_hat, out.mu_hat)
    ok = batch.valid[0]
    assert not torch.allclose(ref.mu[0][ok], out.mu[0][ok])
    none_yet = ~batch.sig_valid[0].any(-1)  # steps without any signal state: nothing to see
    if none_yet.any():
        assert torch.equal(ref.mu[0][:, none_yet], out.mu[0][:, none_yet])


def test_features_of_the_full_scenario():
    from scenario_builder import full_scenario

    from niva.data.features import scene_features
    from niva.data.scenario import scenario_from_proto

    cfg = tiny_config()
    arr = scenario_from_proto(full_scenario())
    f = scene_features(arr, cfg)
    # sim agents first, the scene is translated to the SDC at "now", every map type gets tokens
    assert f.is_sim[: f.is_sim.sum()].all() and not f.is_sim[f.is_sim.sum():].any()
    sdc_row = list(f.track_index).index(arr.sdc_index)
    assert abs(f.pose[sdc_row, 10, :2]).max() < 1e-5
    assert {int(t) for t in f.map_type} >= {17, 18, 19, 20}  # stop sign, crosswalk, speed bump, driveway
    assert f.sig_valid[:, 0].all() and not f.sig_valid[:20, 1].any() and f.sig_valid[40:, 1].all()
    # invalid steps carry no pose
    assert (f.pose[~f.valid] == 0).all()
