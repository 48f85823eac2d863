"""Control of the latent factors: inference -> replay with one factor changed, aggressiveness direction, grid plot."""

from __future__ import annotations

import numpy as np
import torch
from sampler_fixtures import batch_for, one_thread, scenarios, tiny_model  # noqa: F401 (autouse fixture)

from niva.sim.control import (
    StyleDirection,
    agent_controls,
    change_factor,
    fit_style_direction,
    infer_factors,
    parse_per_agent,
)
from niva.sim.sampler import ClosedLoopSampler, SamplerOptions

OPTS = SamplerOptions(num_rollouts=2, num_steps=10, noise_scale=0.0)


def test_resimulate_one_agent_with_one_factor_changed():
    model = tiny_model()
    batch = batch_for(model, scenarios(1))
    q = infer_factors(model, batch)
    K = model.cfg.num_intentions
    assert q.intention_probs.shape[-1] == K
    torch.testing.assert_close(q.intention_probs.sum(-1), torch.ones(q.intention_probs.shape[:-1]))
    same = q.controls()
    other = change_factor(same, 0, 0, intention=(int(q.intention[0, 0]) + 1) % K)
    assert torch.equal(other.intention[0, 1:], same.intention[0, 1:]) and other.intention[0, 0] != same.intention[0, 0]
    sampler = ClosedLoopSampler(model, OPTS)
    a = sampler.sample(batch, [3], controls=same)
    b = sampler.sample(batch, [3], controls=other)
    assert torch.equal(a.intention[0, :, 0], same.intention[0, 0].expand(2))
    assert torch.equal(b.style, a.style)  # the style of every agent is kept ...
    assert float((a.pose[0, :, 0] - b.pose[0, :, 0]).abs().max()) > 1e-3  # ... the changed agent moves differently


def test_aggressiveness_sets_the_component_along_the_direction_and_keeps_the_rest():
    u = np.array([0.6, 0.8, 0.0, 0.0])
    d = StyleDirection(direction=list(u), n_agents=0, speed_per_unit=1.0, corr_speed_fit=1.0, corr_speed_heldout=1.0)
    b = torch.tensor([[1.0, -2.0, 3.0, 0.5]])
    out = d.set_aggressiveness(b, 2.0)
    torch.testing.assert_close((out * torch.tensor(u, dtype=torch.float32)).sum(-1), torch.tensor([2.0]))
    ortho = torch.tensor([[0.8, -0.6, 0.0, 0.0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]])
    torch.testing.assert_close(out @ ortho.T, b @ ortho.T)
    assert np.allclose(d.style(-1.5), -1.5 * u)


def test_style_direction_recovers_a_planted_speed_direction(monkeypatch):
    """With q(b) replaced by a known function of each agent's logged speed, the fit finds that direction."""
    model = tiny_model()
    planted = torch.tensor([0.0, 0.6, -0.8, 0.0])

    def fake_infer(batch):
        pose, valid = batch.pose[:, :, 10:, :2], batch.valid[:, :, 10:]
        ok = (valid[:, :, 1:] & valid[:, :, :-1]).float()
        step = (pose[:, :, 1:] - pose[:, :, :-1]).norm(dim=-1) / 0.1
        speed = (step * ok).sum(-1) / ok.sum(-1).clamp(min=1)  # [B, N] mean logged future speed
        gen = torch.Generator().manual_seed(0)
        noise = 0.05 * torch.randn(*speed.shape, 4, generator=gen)
        mean = (speed - 7.5)[..., None] * planted + noise
        return mean, torch.zeros_like(mean)

    monkeypatch.setattr(model, "infer_style", fake_infer)
    d = fit_style_direction(model, scenarios(4), min_future_steps=20)
    assert d.n_agents >= 10
    assert float(np.dot(d.vector, planted.numpy())) > 0.99  # the right direction, signed "faster = larger"
    assert d.corr_speed_heldout > 0.95 and d.speed_per_unit > 0


def test_cli_maps_become_per_agent_controls():
    model = tiny_model()
    arrays = scenarios(1)
    batch = batch_for(model, arrays)
    assert parse_per_agent("2", int) == {None: 2} and parse_per_agent("101=1,102=0", int) == {101: 1, 102: 0}
    from niva.data.features import scene_features

    ids = [arrays[0].tracks.object_id[scene_features(arrays[0], model.cfg).track_index]]
    d = StyleDirection(direction=[1.0, 0, 0, 0], n_agents=0, speed_per_unit=1.0, corr_speed_fit=1.0,
                       corr_speed_heldout=1.0)
    c = agent_controls(batch, ids, model, intention={int(ids[0][1]): 2}, aggressiveness={None: 1.5}, direction=d)
    assert c.intention[0, 1] == 2 and bool((c.intention[0, [0, 2]] == -1).all())
    n = int(batch.agent_mask[0].sum())
    assert bool(c.style_mask[0, :n].all()) and torch.allclose(c.style[0, :n, 0], torch.full((n,), 1.5))


def test_control_grid_png(tmp_path):
    from niva.sim.control_plot import _pick_agent, control_grid, plot_control_grid

    model = tiny_model()
    arr = scenarios(1)[0]
    d = StyleDirection(direction=[0.5, 0.5, 0.5, 0.5], n_agents=0, speed_per_unit=1.0, corr_speed_fit=1.0,
                       corr_speed_heldout=1.0)
    poses, j, scene = control_grid(model, arr, agent_track=_pick_agent(arr, None), styles=[-1.0, 1.0],
                                   direction=d, num_rollouts=2)
    K = model.cfg.num_intentions
    assert poses.shape[:3] == (2, K, 2)
    assert not np.allclose(poses[0, 0, :, j], poses[0, 1, :, j])  # columns differ in the chosen agent's intention
    others = [n for n in range(poses.shape[3]) if n != j]
    # every cell uses the same seed and the others' inferred factors: only the chosen agent's factor changes, and
    # the others feel it only through interaction (tiny here), never through their own draws
    assert np.allclose(poses[0, 0, :, others, 0], poses[1, 1, :, others, 0], atol=1e-4)
    path = plot_control_grid(arr, poses, j, scene, [-1.0, 1.0], tmp_path / "grid.png", d)
    assert path.stat().st_size > 10_000


def test_saved_direction_is_reused_only_for_the_same_checkpoint(tmp_path, monkeypatch):
    import niva.sim.control as control

    ckpt = tmp_path / "last.pt"
    ckpt.write_bytes(b"weights v1")
    fits = []

    def fake_fit(model, scenarios, **kw):
        fits.append(1)
        return StyleDirection(direction=[1.0, 0, 0, 0], n_agents=len(fits), speed_per_unit=1.0, corr_speed_fit=1.0,
                              corr_speed_heldout=1.0)

    monkeypatch.setattr(control, "fit_style_direction", fake_fit)
    monkeypatch.setattr(control, "training_scenarios", lambda data: iter(()))
    first = control.ensure_style_direction(None, ckpt, data=tmp_path, progress=False)
    again = control.ensure_style_direction(None, ckpt, data=tmp_path, progress=False)
    assert len(fits) == 1 and again.n_agents == first.n_agents == 1
    assert control.direction_path(ckpt).is_file()
    ckpt.write_bytes(b"weights v2, retrained")
    assert control.ensure_style_direction(None, ckpt, data=tmp_path, progress=False).n_agents == 2
