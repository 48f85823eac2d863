"""Tiny NIVA models and batches for the sampler tests (random init is enough: the properties tested hold for any
weights). The adaLN gates start at zero (identity blocks), so the fixture gives them random values: otherwise
style and the agent-to-agent path would have no effect at all and a test of "style is honoured" could not fail."""

from __future__ import annotations

import pytest
import torch
from scenario_builder import two_lane_scenario

from niva.data.features import collate, scene_features
from niva.data.scenario import scenario_from_proto
from niva.model.config import NivaConfig
from niva.model.niva import Niva


def tiny_model(seed: int = 0, **changes) -> Niva:
    torch.manual_seed(seed)
    cfg = NivaConfig.profile("tiny").replace(**changes)
    model = Niva(cfg)
    with torch.no_grad():
        for blk in model.blocks:  # break adaLN-Zero's identity start so style and intention matter
            blk.modulation[1].weight.normal_(0.0, 0.2)
            blk.modulation[1].bias.normal_(0.0, 0.2)
        model.head_dlogvar.weight.normal_(0.0, 0.02)
        model.head_mu_hat.weight.mul_(20.0)  # actions of metres per step, so trajectories visibly differ
    return model.eval()


def scenarios(n: int = 2):
    return [scenario_from_proto(two_lane_scenario(f"sampler{i}", num_agents=3 + i, seed=i)) for i in range(n)]


def batch_for(model: Niva, arrays):
    return collate([scene_features(a, model.cfg) for a in arrays])


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """One intra-op thread while these tests run: the tiny model's ops are microseconds long, and on a shared
    2-core box torch's thread pool only adds contention (seen: 3-10x slower). Restored afterwards."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
