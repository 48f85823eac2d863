"""``NivaPolicy`` behind the harness's runner: world frame, sim-agent order, seeds, checkpoint, parameter count."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from sampler_fixtures import one_thread, scenarios, tiny_model  # noqa: F401 (autouse fixture)

from niva.sim.batch import build_batch, scenario_seed, signal_schedule
from niva.sim.niva_policy import NivaPolicy
from niva.sim.registry import available_policies, get_policy
from niva.sim.runner import simulate_batch


@pytest.fixture(scope="module")
def arrays():
    return scenarios(2)


@pytest.fixture(scope="module")
def model():
    return tiny_model()


def simulate(policy, arrays, seed=0, rollouts=2):
    batch = build_batch(arrays, [scenario_seed(seed, a.scenario_id) for a in arrays])
    return simulate_batch(policy, batch, rollouts, signal_schedule(arrays))


def test_rollouts_in_world_frame_for_every_sim_agent(model, arrays):
    out = simulate(NivaPolicy(model=model), arrays)
    for arr, r in zip(arrays, out):
        sim = np.flatnonzero(arr.is_sim_agent)
        assert r.trajectory.shape == (2, len(sim), 80, 4)
        assert np.array_equal(r.object_id, arr.tracks.object_id[sim])
        assert np.isfinite(r.trajectory).all()
        now = np.stack([arr.tracks.x[sim, 10], arr.tracks.y[sim, 10]], -1)
        first = r.trajectory[:, :, 0, :2]
        # the first simulated step is one 10 Hz step away from each agent's own current position (world frame)
        assert float(np.abs(first - now[None]).max()) < 5.0
        assert not np.allclose(r.trajectory[0], r.trajectory[1])


def test_scenario_rollouts_do_not_depend_on_batching(model, arrays):
    together = simulate(NivaPolicy(model=model), arrays)
    alone = simulate(NivaPolicy(model=model), arrays[1:])
    np.testing.assert_allclose(alone[0].trajectory, together[1].trajectory, atol=1e-3, rtol=0)
    again = simulate(NivaPolicy(model=model), arrays)
    assert np.array_equal(again[0].trajectory, together[0].trajectory)


def test_registry_builds_it_from_a_checkpoint(model, tmp_path):
    from niva.model.train import save_checkpoint

    path = tmp_path / "last.pt"
    save_checkpoint(path, model, None, None, 0, {})
    assert "niva" in available_policies()
    policy = get_policy("niva", checkpoint=str(path), n_map=4)
    expected = sum(p.numel() for p in model.parameters())
    assert policy.num_parameters == expected > 0
    assert policy.describe()["num_parameters"] == expected and policy.describe()["n_map"] == 4
    for a, b in zip(policy.model.state_dict().values(), model.state_dict().values()):
        assert torch.equal(a, b)
    with pytest.raises(FileNotFoundError):
        get_policy("niva", checkpoint=str(tmp_path / "missing.pt"))


def test_cli_options_reach_only_the_niva_policy():
    import argparse

    from niva.cli.options import policy_kwargs
    from niva.cli.rollout import add_arguments

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["--policy", "niva", "--checkpoint", "x.pt", "--n-map", "64", "--intention", "101=2"])
    assert policy_kwargs(args) == {"checkpoint": "x.pt", "n_map": 64, "intention": "101=2"}
    args = parser.parse_args(["--policy", "constant-velocity", "--n-map", "64"])
    assert policy_kwargs(args) == {}


def test_intention_option_fixes_the_named_agent(model, arrays):
    oid = int(arrays[0].tracks.object_id[np.flatnonzero(arrays[0].is_sim_agent)[0]])
    policy = NivaPolicy(model=model, intention=f"{oid}=2")
    batch = build_batch(arrays[:1], [5])
    state = policy.start(batch, 2, batch.seeds)
    draws = state["state"].draws
    row = int(state["rows"][0, 0])
    assert bool((draws.intention[0, :, row] == 2).all())
    assert policy.describe()["intention"] == {str(oid): 2}
