"""The convergence rule: a validation-NLL plateau, as a pure function of the history, and the trainer's use of it."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from model_fixtures import scenes, tiny_config

from niva.model.early_stop import PlateauRule, plateau_step, pretrain_end, stop_reason
from niva.model.train import train

ROOT = Path(__file__).resolve().parents[2]
RULE = PlateauRule(min_delta=0.2, evals=3)  # the standard profile's rule


def history(values, every=200):
    return [{"step": every * (i + 1), "val_nll": v} for i, v in enumerate(values)]


def test_fires_when_the_best_nll_improved_less_than_min_delta_over_the_window():
    # best-so-far: -10, -11, -12, -12.1, -12.15: over 3 evaluations -11 -> -12.15 is 1.15 (no), then
    # -12 -> -12.15 = 0.15 < 0.2 at the 6th evaluation
    h = history([-10, -11, -12, -12.1, -12.15, -12.15, -12.3])
    assert plateau_step(h, RULE, planned=10_000) == 1200
    assert pretrain_end(h, RULE, planned=10_000) == 1200
    assert pretrain_end(h, RULE, planned=800) == 800  # the cap comes first: no plateau within the schedule
    assert stop_reason(h, RULE, 800) == {"reason": "cap", "pretrain_steps": 800, "rule": RULE.describe()}
    assert stop_reason(h, None, 800)["reason"] == "no rule"


def test_a_worsening_curve_is_a_plateau_and_nan_or_duplicates_do_not_count():
    h = history([-10, -12, -11, -11.5, -11.8])  # overfitting: the best (-12) is not beaten for 3 evaluations
    assert plateau_step(h, RULE, 10_000) == 1000
    noisy = [{"step": 200, "val_nll": float("nan")}, *history([-10, -12, -11, -11.5, -11.8])]
    assert plateau_step(noisy, RULE, 10_000) == 1000
    resumed = [*history([-10, -12, -11]), {"step": 600, "val_nll": -11.0}]  # a resume records step 600 twice
    assert plateau_step(resumed, RULE, 10_000) is None  # three distinct evaluations only: the window is not full


def test_pretrain_end_is_idempotent():
    h = history([-10, -11, -12, -12.1, -12.15, -12.15])
    end = pretrain_end(h, RULE, 10_000)
    assert pretrain_end(h, RULE, end) == end


def test_the_ablation_default_meets_the_rule_exactly_at_its_cap():
    # models/niva_cpu_ablation.provenance.json (the standard profile's reused default model, the shipped file until
    # 2026-12-20): its validation history; the standard profile's rule fires at step 1,600, the end of its
    # teacher-forced schedule - so the committed model is what a standard-profile cell would train.
    prov = json.loads((ROOT / "models" / "niva_cpu_ablation.provenance.json").read_text())
    curve = prov["validation_history"]
    assert plateau_step(curve, RULE, planned=1600) == 1600
    assert plateau_step(curve, RULE, planned=1400) is None


@pytest.mark.parametrize("bad", [dict(min_delta=0, evals=3), dict(min_delta=0.1, evals=0)])
def test_rule_needs_a_positive_delta_and_window(bad):
    with pytest.raises(ValueError):
        PlateauRule(**bad)


def test_the_trainer_ends_the_teacher_forced_stage_at_the_plateau_then_fine_tunes(tmp_path):
    arrays = scenes() * 2
    always = PlateauRule(min_delta=1e9, evals=1)  # fires at the second validation (step 4)
    cfg = tiny_config(max_steps=12, eval_every=2, checkpoint_every=100, finetune_steps=2, finetune_candidates=2)
    result = train(cfg, train_cache=arrays, val_cache=arrays, out_dir=tmp_path / "run", progress=False,
                   tensorboard=False, eval_initial=False, early_stop=always)
    assert result.steps == 4 + 2
    state = torch.load(tmp_path / "run" / "last.pt", weights_only=False)
    assert [h["step"] for h in state["history"]][:2] == [2, 4]
    assert state["optimizer"]["param_groups"][0]["lr"] == pytest.approx(cfg.finetune_lr)
    without = train(cfg.replace(finetune_steps=0), train_cache=arrays, val_cache=arrays, out_dir=tmp_path / "ft0",
                    progress=False, tensorboard=False, eval_initial=False, early_stop=always)
    assert without.steps == 4


def test_a_resumed_run_keeps_the_stop_its_history_decided(tmp_path, monkeypatch):
    import niva.model.train as trainer

    arrays = scenes() * 2
    always = PlateauRule(min_delta=1e9, evals=1)
    cfg = tiny_config(max_steps=12, eval_every=2, checkpoint_every=5, finetune_steps=2, finetune_candidates=2)
    kwargs = dict(train_cache=arrays, val_cache=arrays, progress=False, tensorboard=False, eval_initial=False,
                  early_stop=always)
    straight = train(cfg, out_dir=tmp_path / "a", **kwargs)

    class Killed(Exception):
        pass

    real = trainer.save_checkpoint

    def save_then_die(path, model, optimizer, scheduler, step, extra):
        real(path, model, optimizer, scheduler, step, extra)
        if step == 5:  # the first fine-tuning step after the plateau at step 4
            raise Killed

    monkeypatch.setattr(trainer, "save_checkpoint", save_then_die)
    with pytest.raises(Killed):
        train(cfg, out_dir=tmp_path / "b", **kwargs)
    monkeypatch.setattr(trainer, "save_checkpoint", real)
    resumed = train(cfg, out_dir=tmp_path / "b", resume=True, **kwargs)
    assert straight.steps == resumed.steps == 6  # not 12 + 2: the resumed run knows pretraining ended at 4
    a = torch.load(tmp_path / "a" / "last.pt", weights_only=False)["model"]
    b = torch.load(tmp_path / "b" / "last.pt", weights_only=False)["model"]
    assert all(torch.equal(v, b[k]) for k, v in a.items())
