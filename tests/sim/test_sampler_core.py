"""Closed-loop sampler (spec section 7): causality, determinism, controls, cache equality, conditioning."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from sampler_fixtures import batch_for, one_thread, scenarios, tiny_model  # noqa: F401 (autouse fixture)

from niva.sim.sampler import ClosedLoopSampler, Conditioning, Controls, SamplerOptions, draw_factors

STEPS = 12
OPTS = SamplerOptions(num_rollouts=3, num_steps=STEPS)


@pytest.fixture(scope="module")
def model():
    return tiny_model()


@pytest.fixture(scope="module")
def batch(model):
    return batch_for(model, scenarios(2))


def run(model, batch, seeds=(1, 2), **opts):
    return ClosedLoopSampler(model, dataclasses.replace(OPTS, **opts)).sample(batch, list(seeds))


def test_rollouts_move_and_differ(model, batch):
    res = run(model, batch)
    assert res.pose.shape == (2, 3, batch.agent_mask.shape[1], STEPS, 4)
    sim = res.simulated
    start = batch.pose[:, :, 10]
    moved = (res.pose[:, 0, :, -1, :2] - start[..., :2]).norm(dim=-1)
    assert bool((moved[sim] > 0.1).all())  # every simulated agent moves
    assert not torch.allclose(res.pose[:, 0], res.pose[:, 1])  # rollouts are different samples
    frozen = ~sim & batch.agent_mask  # a track that vanished before "now" is context only, never moved
    assert bool(frozen.any())
    assert torch.equal(res.pose[:, 0][frozen], start[frozen][:, None].expand(-1, STEPS, -1))


def test_logged_future_is_never_read(model, batch):
    """The batch holds the logged future (validation data); scrambling it must change nothing but nothing."""
    poisoned = dataclasses.replace(batch, pose=batch.pose.clone(), valid=batch.valid.clone())
    poisoned.pose[:, :, 11:] = 1.0e4 * torch.randn_like(poisoned.pose[:, :, 11:])
    poisoned.valid[:, :, 11:] = ~poisoned.valid[:, :, 11:]
    assert torch.equal(run(model, batch).pose, run(model, poisoned).pose)


def test_step_t_does_not_depend_on_later_steps(model, batch):
    """Closed-loop causality: changing the noise of steps >= 6 leaves steps < 6 unchanged and changes later ones."""
    opts = dataclasses.replace(OPTS, noise="fresh")
    sampler = ClosedLoopSampler(model, opts)
    counts = [int(c) for c in batch.agent_mask.sum(1)]
    draws = draw_factors(model, counts, batch.agent_mask.shape[1], [1, 2], opts)
    changed = dataclasses.replace(draws, noise=draws.noise.clone())
    changed.noise[:, :, 6:] = torch.randn_like(changed.noise[:, :, 6:])
    a = sampler.sample(batch, [1, 2], draws=draws).pose
    b = sampler.sample(batch, [1, 2], draws=changed).pose
    assert torch.equal(a[..., :6, :], b[..., :6, :])
    assert not torch.allclose(a[..., 6:, :], b[..., 6:, :])


def test_deterministic_for_a_seed_and_independent_of_batch_mates(model, batch):
    a, b = run(model, batch), run(model, batch)
    assert torch.equal(a.pose, b.pose)
    assert not torch.allclose(a.pose, run(model, batch, seeds=(3, 2)).pose)
    alone = run(model, batch_for(model, scenarios(2)[1:]), seeds=(2,))
    n = alone.pose.shape[2]
    torch.testing.assert_close(alone.pose, a.pose[1:, :, :n], atol=1e-4, rtol=0)


@pytest.mark.parametrize("noise", ["fixed", "fresh"])
def test_cached_equals_reencoding_and_sequential(model, batch, noise):
    cached = run(model, batch, noise=noise)
    reenc = run(model, batch, noise=noise, cached=False)
    torch.testing.assert_close(cached.pose, reenc.pose, atol=1e-4, rtol=0)
    seq = ClosedLoopSampler(model, dataclasses.replace(OPTS, noise=noise)).sample_sequential(batch, [1, 2])
    torch.testing.assert_close(cached.pose, seq.pose, atol=1e-4, rtol=0)
    chunked = run(model, batch, noise=noise, rows_per_call=4)  # 6 rows in calls of 4 + 2
    torch.testing.assert_close(cached.pose, chunked.pose, atol=1e-4, rtol=0)


def test_fixed_noise_is_one_vector_per_rollout(model, batch):
    opts = dataclasses.replace(OPTS, noise="fixed")
    d = draw_factors(model, [4, 5], 5, [1, 2], opts)
    assert d.noise.shape == (2, 3, 5, 4)
    d = draw_factors(model, [4, 5], 5, [1, 2], dataclasses.replace(opts, noise="fresh"))
    assert d.noise.shape == (2, 3, STEPS, 5, 4)


def test_correlated_fresh_noise_is_standard_normal_with_the_asked_lag_one_correlation():
    from niva.sim.sampler import ar1_noise

    nu = torch.randn(4000, 30, 2, generator=torch.Generator().manual_seed(0))
    x = ar1_noise(nu, 0.8)
    assert torch.equal(x[:, 0], nu[:, 0])
    assert abs(float(x.std()) - 1.0) < 0.03 and abs(float(x[:, -1].std()) - 1.0) < 0.04  # stationary marginal
    lag1 = float((x[:, 1:] * x[:, :-1]).mean())
    lag5 = float((x[:, 5:] * x[:, :-5]).mean())
    assert abs(lag1 - 0.8) < 0.02 and abs(lag5 - 0.8 ** 5) < 0.03
    assert abs(float((nu[:, 1:] * nu[:, :-1]).mean())) < 0.02  # the input was independent


def test_noise_rho_changes_only_the_fresh_noise_and_zero_keeps_the_old_draws(model, batch):
    fresh = dataclasses.replace(OPTS, noise="fresh")
    d0 = draw_factors(model, [4, 5], 5, [1, 2], fresh)
    d1 = draw_factors(model, [4, 5], 5, [1, 2], dataclasses.replace(fresh, noise_rho=0.9))
    assert torch.equal(d0.intention, d1.intention) and torch.equal(d0.style, d1.style)
    assert torch.equal(d0.noise[:, :, 0], d1.noise[:, :, 0]) and not torch.equal(d0.noise, d1.noise)
    fixed = dataclasses.replace(OPTS, noise="fixed")
    assert torch.equal(draw_factors(model, [4, 5], 5, [1, 2], fixed).noise,
                       draw_factors(model, [4, 5], 5, [1, 2], dataclasses.replace(fixed, noise_rho=0.9)).noise)
    with pytest.raises(ValueError, match="noise_rho"):
        SamplerOptions(noise_rho=1.0)
    smooth = run(model, batch, noise="fresh", noise_rho=0.9)
    rough = run(model, batch, noise="fresh")
    assert not torch.allclose(smooth.pose, rough.pose)


def test_fixed_intention_and_style_are_honoured(model, batch):
    B, N = batch.agent_mask.shape
    Sb = model.cfg.style_dim
    style = torch.randn(B, N, Sb, generator=torch.Generator().manual_seed(5))
    ctl = Controls(intention=torch.full((B, N), 1), style=style)
    opts = dict(noise_scale=0.0)
    r1 = ClosedLoopSampler(model, dataclasses.replace(OPTS, **opts)).sample(batch, [1, 2], controls=ctl)
    r2 = ClosedLoopSampler(model, dataclasses.replace(OPTS, **opts)).sample(batch, [7, 8], controls=ctl)
    assert bool((r1.intention == 1).all()) and torch.equal(r1.style, style[:, None].expand_as(r1.style))
    # z, b fixed and no noise: nothing random is left, so seeds and rollouts agree exactly
    assert torch.equal(r1.pose, r2.pose)
    assert torch.equal(r1.pose[:, 0], r1.pose[:, 2])
    # ... and the factors matter: another intention, or another style, changes the trajectories
    other_z = ClosedLoopSampler(model, dataclasses.replace(OPTS, **opts)).sample(
        batch, [1, 2], controls=Controls(intention=torch.full((B, N), 2), style=style))
    other_b = ClosedLoopSampler(model, dataclasses.replace(OPTS, **opts)).sample(
        batch, [1, 2], controls=Controls(intention=torch.full((B, N), 1), style=-style))
    sim = r1.simulated
    assert float((other_z.pose[:, 0] - r1.pose[:, 0])[sim].abs().max()) > 1e-3
    assert float((other_b.pose[:, 0] - r1.pose[:, 0])[sim].abs().max()) > 1e-3
    # a partial control: only agent 0 of scene 0 fixed, the others keep their prior draws
    mask = torch.zeros(B, N, dtype=torch.bool)
    mask[0, 0] = True
    part = ClosedLoopSampler(model, OPTS).sample(
        batch, [1, 2], controls=Controls(intention=torch.where(mask, 2, -1), style=style, style_mask=mask))
    free = ClosedLoopSampler(model, OPTS).sample(batch, [1, 2])
    assert bool((part.intention[0, :, 0] == 2).all())
    assert torch.equal(part.intention[:, :, 1:], free.intention[:, :, 1:])
    assert torch.equal(part.style[0, :, 0], style[0, 0].expand(3, Sb))
    assert torch.equal(part.style[:, :, 1:], free.style[:, :, 1:])


@pytest.mark.parametrize("exact", [False, True])
def test_conditioning_on_an_observed_step_pulls_the_rollout_to_it(model, batch, exact):
    free = run(model, batch)
    B, N = batch.agent_mask.shape
    k = 4
    target = free.pose[:, 0].clone()  # [B, N, T, 4] the first rollout, agent 0 shifted 1.5 m sideways at step k
    target[:, 0, :, 1] += 1.5
    mask = torch.zeros(B, N, STEPS, dtype=torch.bool)
    mask[:, 0, k] = True
    sampler = ClosedLoopSampler(model, dataclasses.replace(OPTS, exact_observations=exact))
    cond = sampler.sample(batch, [1, 2], conditioning=Conditioning(target, mask))
    before = (free.pose[:, :, 0, k + 1, :2] - target[:, None, 0, k + 1, :2]).norm(dim=-1)
    after = (cond.pose[:, :, 0, k + 1, :2] - target[:, None, 0, k + 1, :2]).norm(dim=-1)
    assert bool((after < before - 1.0).all())  # the next prediction moves toward the observation, every rollout
    hit = (cond.pose[:, :, 0, k, :2] - target[:, None, 0, k, :2]).norm(dim=-1)
    assert float(hit.max()) < (1e-4 if exact else 0.05)  # the posterior mean reproduces the observed step
    torch.testing.assert_close(cond.pose[..., :k, :], free.pose[..., :k, :])  # nothing before it changes


@pytest.mark.parametrize("cached", [True, False])
def test_never_simulated_agents_are_dropped_without_changing_anything(model, batch, monkeypatch, cached):
    """The sampler leaves agents that are not valid at the current step out of the network batch; they never
    influence simulated agents (masked as keys), so the rollouts equal those of the network run on every agent."""
    import niva.sim.sampler as sampler_module

    sim = batch.agent_mask & batch.valid[:, :, 10]
    assert sampler_module.simulated_first(sim) is not None  # the fixture has agents to drop
    steps = STEPS if cached else 4
    dropped = run(model, batch, cached=cached, num_steps=steps, noise="fresh")
    monkeypatch.setattr(sampler_module, "simulated_first", lambda simulated: None)
    every_agent = run(model, batch, cached=cached, num_steps=steps, noise="fresh")
    torch.testing.assert_close(dropped.pose, every_agent.pose, atol=1e-4, rtol=0)
    assert torch.equal(dropped.simulated, every_agent.simulated)
    assert torch.equal(dropped.intention, every_agent.intention)
