"""Checkpoint provenance: recorded by training, exported with the weights, and a checkpoint that does not fit the
data or the code is refused with how to retrain."""

from __future__ import annotations

import json

import pytest
import torch
from model_fixtures import scenes, tiny_config

from niva.model.checkpoint import load_checkpoint
from niva.model.provenance import (
    SHIPPED_CHECKPOINT,
    CheckpointMismatch,
    check_fits,
    data_fingerprint,
    export,
    provenance_path,
    set_sampling_defaults,
)
from niva.model.train import train


def _synth_dir(path, version="1.3.0", seed=0):
    path.mkdir(parents=True, exist_ok=True)
    (path / "manifest.json").write_text(json.dumps({"generator": "niva-synth", "generator_version": version,
                                                     "seed": seed, "profile": "default", "counts": {"training": 4}}))
    return path


def test_training_records_provenance_and_export_keeps_it(tmp_path):
    data = _synth_dir(tmp_path / "synth")
    cfg = tiny_config(max_steps=2, eval_every=1000, checkpoint_every=1000)
    res = train(cfg, train_cache=scenes(), val_cache=scenes(), out_dir=tmp_path / "run", progress=False,
                tensorboard=False, provenance={"command": "niva train test", "data": data_fingerprint(data)})
    target = export(res.checkpoint_path, tmp_path / "models" / "m.pt")
    prov = json.loads(provenance_path(target).read_text())
    assert prov["command"] == "niva train test" and prov["steps"] == 2 and prov["wall_s"] > 0
    assert prov["data"]["generator_version"] == "1.3.0" and prov["config_fingerprint"]
    assert prov["val_final"]["val_nll"] == pytest.approx(res.val_final["nll"])
    assert "optimizer" not in torch.load(target, weights_only=False)  # weights only: small
    model, cfg2 = load_checkpoint(target)
    assert cfg2 == cfg.replace(seed=0)
    assert check_fits(target, data)["steps"] == 2  # the data it was trained on: accepted
    with pytest.raises(CheckpointMismatch, match="generator 1.4.0.*make train"):
        check_fits(target, _synth_dir(tmp_path / "other", version="1.4.0"))
    womd = tmp_path / "womd"
    (womd / "training").mkdir(parents=True)
    (womd / "training" / "training.tfrecord-00000-of-00001").write_bytes(b"x")
    with pytest.raises(CheckpointMismatch, match="not on WOMD.*make train WOMD="):
        check_fits(target, womd)
    with pytest.raises(CheckpointMismatch, match="another 'cpu' config"):
        check_fits(target, data, profile="cpu")


def test_a_sampling_default_changes_in_place_with_the_weights_and_the_fit_kept(tmp_path):
    import hashlib

    data = _synth_dir(tmp_path / "synth")
    cfg = tiny_config(max_steps=2, eval_every=1000, checkpoint_every=1000)
    res = train(cfg, train_cache=scenes(), out_dir=tmp_path / "run", progress=False, tensorboard=False,
                provenance={"command": "niva train test", "data": data_fingerprint(data)})
    target = export(res.checkpoint_path, tmp_path / "models" / "m.pt")
    before = torch.load(target, weights_only=False)
    set_sampling_defaults(target, {"sample_gap_brake": 3.0}, why="a new rule", date="2026-12-20")
    after = torch.load(target, weights_only=False)
    assert after["config"]["sample_gap_brake"] == 3.0 and before["config"].get("sample_gap_brake", 0.0) == 0.0
    assert all(torch.equal(before["model"][k], after["model"][k]) for k in before["model"])
    assert after["step"] == before["step"] and after["history"] == before["history"]
    prov = json.loads(provenance_path(target).read_text())
    assert prov["sampling_changes"][-1] == {"date": "2026-12-20", "field": "sample_gap_brake", "value": 3.0,
                                            "why": "a new rule"}
    assert prov["config"]["sample_gap_brake"] == 3.0 and prov["command"] == "niva train test"
    assert prov["file_sha256"] == hashlib.sha256(target.read_bytes()).hexdigest()
    _, loaded = load_checkpoint(target)
    assert loaded.sample_gap_brake == 3.0 and check_fits(target, data)["steps"] == 2  # the same model still fits
    with pytest.raises(ValueError, match="only sampling fields.*not d_model"):
        set_sampling_defaults(target, {"d_model": 64}, why="no", date="2026-12-20")


def test_a_killed_and_resumed_run_reports_the_wall_time_of_every_session(tmp_path, monkeypatch):
    from niva.model.niva import Niva

    cfg = tiny_config(max_steps=4, eval_every=1000, checkpoint_every=2)
    real, calls = Niva.loss, []

    def dies_at_step_3(self, *args, **kwargs):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt  # the job killed after the step-2 checkpoint
        return real(self, *args, **kwargs)

    monkeypatch.setattr(Niva, "loss", dies_at_step_3)
    with pytest.raises(KeyboardInterrupt):
        train(cfg, train_cache=scenes(), out_dir=tmp_path, progress=False, tensorboard=False)
    earlier = torch.load(tmp_path / "last.pt", weights_only=False)["provenance"]["wall_s"]
    assert earlier > 0  # the periodic checkpoint says what the killed session had cost by then
    monkeypatch.setattr(Niva, "loss", real)
    res = train(cfg, train_cache=scenes(), out_dir=tmp_path, progress=False, tensorboard=False, resume=True)
    assert res.steps == 4
    assert res.total_wall_s == pytest.approx(earlier + res.wall_s)
    assert "all sessions" in res.report()[1]
    final = torch.load(tmp_path / "last.pt", weights_only=False)["provenance"]["wall_s"]
    assert final == pytest.approx(res.total_wall_s)


@pytest.mark.skipif(not SHIPPED_CHECKPOINT.is_file(), reason="models/niva_cpu.pt is not in this checkout")
def test_shipped_checkpoint_loads_and_fits_the_default_data(tmp_path):
    model, cfg = load_checkpoint(SHIPPED_CHECKPOINT)
    prov = json.loads(provenance_path(SHIPPED_CHECKPOINT).read_text())
    assert prov["data"]["kind"] == "synthetic" and prov["steps"] > 0 and prov["command"].startswith("niva train")
    assert model.num_parameters() == prov["num_parameters"]
    manifest = prov["data"]["manifest"]
    same = tmp_path / "same"
    same.mkdir()
    (same / "manifest.json").write_text(json.dumps(manifest))
    check_fits(SHIPPED_CHECKPOINT, same, profile="cpu")  # its own data and the code's cpu profile: accepted
    other = tmp_path / "other"
    other.mkdir()
    (other / "manifest.json").write_text(json.dumps({**manifest, "seed": manifest["seed"] + 7}))
    with pytest.raises(CheckpointMismatch, match="make train"):
        check_fits(SHIPPED_CHECKPOINT, other, profile="cpu")
