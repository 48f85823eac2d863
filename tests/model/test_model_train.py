"""NIVA training: a tiny overfit, bit-for-bit resume, the LR schedule, weight decay groups, config round trip."""

from __future__ import annotations

import math

import torch
from model_fixtures import scenes, tiny_config

from niva.model.checkpoint import load_checkpoint
from niva.model.config import NivaConfig
from niva.model.niva import Niva
from niva.model.train import lr_factor, make_optimizer, subset_indices, train


def test_tiny_overfit_lowers_the_loss(tmp_path):
    arrays = scenes()
    cfg = tiny_config(max_steps=40, lr=3e-3, warmup_steps=5, eval_every=1000, checkpoint_every=1000)
    res = train(cfg, train_cache=arrays, val_cache=arrays, out_dir=tmp_path, progress=False, tensorboard=False)
    assert res.steps == 40
    assert res.val_final["nll"] < res.val_initial["nll"] - 1.0, (res.val_initial, res.val_final)
    model, cfg2 = load_checkpoint(res.checkpoint_path)
    assert cfg2 == cfg.replace(seed=0) and model.num_parameters() == res.num_parameters
    assert res.peak_memory_bytes > 0 and res.scenarios_per_s > 0


def test_resume_is_bit_for_bit(tmp_path):
    arrays = scenes() * 2  # 4 scenarios, batch 2: resume crosses an epoch boundary
    cfg = tiny_config(max_steps=6, checkpoint_every=3, eval_every=1000, dropout=0.1)
    straight = train(cfg, train_cache=arrays, out_dir=tmp_path / "a", progress=False, tensorboard=False)
    # the same run, killed right after its step-3 checkpoint, then resumed
    run3 = tmp_path / "c"
    _train_until(cfg, arrays, run3, stop_at=3)
    resumed = train(cfg, train_cache=arrays, out_dir=run3, progress=False, tensorboard=False, resume=True)
    assert straight.steps == resumed.steps == 6
    a = torch.load(tmp_path / "a" / "last.pt", weights_only=False)
    b = torch.load(run3 / "last.pt", weights_only=False)
    for k, v in a["model"].items():
        assert torch.equal(v, b["model"][k]), k
    assert a["optimizer"]["state"].keys() == b["optimizer"]["state"].keys()
    for k in a["optimizer"]["state"]:
        assert torch.equal(a["optimizer"]["state"][k]["exp_avg"], b["optimizer"]["state"][k]["exp_avg"])


def _train_until(cfg, arrays, out, stop_at):
    """Run the 6-step schedule but interrupt it right after the checkpoint at ``stop_at``."""
    import niva.model.train as T

    real = T.save_checkpoint

    class Stop(Exception):
        pass

    def save_then_stop(path, model, optimizer, scheduler, step, extra):
        real(path, model, optimizer, scheduler, step, extra)
        if step == stop_at:
            raise Stop

    T.save_checkpoint = save_then_stop
    try:
        train(cfg, train_cache=arrays, out_dir=out, progress=False, tensorboard=False)
    except Stop:
        pass
    finally:
        T.save_checkpoint = real
    assert torch.load(out / "last.pt", weights_only=False)["step"] == stop_at


def test_lr_schedule_warmup_then_cosine():
    cfg = NivaConfig(lr=2e-4, min_lr=3e-7, warmup_steps=1000)
    f = [lr_factor(s, cfg, 10_000) for s in (0, 499, 999, 1000, 5500, 10_000)]
    assert math.isclose(f[0] * 2e-4, 2e-7) and math.isclose(f[1], 0.5) and f[2] == 1.0 and f[3] == 1.0
    assert math.isclose(f[4], (1 + 3e-7 / 2e-4) / 2, rel_tol=1e-6)
    assert math.isclose(f[5] * 2e-4, 3e-7)


def test_weight_decay_on_linear_weights_only():
    model = Niva(tiny_config())
    opt = make_optimizer(model, model.cfg)
    decay, other = opt.param_groups
    assert decay["weight_decay"] == 0.01 and other["weight_decay"] == 0.0
    linear_w = {id(m.weight) for m in model.modules() if isinstance(m, torch.nn.Linear)}
    assert {id(p) for p in decay["params"]} == linear_w
    assert id(model.intention.weight) in {id(p) for p in other["params"]}
    assert len(decay["params"]) + len(other["params"]) == len(list(model.parameters()))


def test_data_ratio_subset_is_fixed_by_seed():
    a, b, c = subset_indices(100, 0.1, 0), subset_indices(100, 0.1, 0), subset_indices(100, 0.1, 1)
    assert a == b and a != c and len(a) == 10 and subset_indices(7, 1.0, 3) == list(range(7))


def test_config_yaml_round_trip(tmp_path):
    cfg = NivaConfig.profile("cpu").replace(n_map=64, action_scale=(1.0, 0.2, 0.1, 0.1))
    cfg.to_yaml(tmp_path / "c.yaml")
    assert NivaConfig.from_yaml(tmp_path / "c.yaml") == cfg
    assert NivaConfig.from_yaml("configs/niva_paper.yaml") == NivaConfig()
    assert 0.95e6 < Niva(NivaConfig()).num_parameters() < 1.1e6  # the paper's "about 1.0 M"
