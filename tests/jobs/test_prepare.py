"""What the jobs make when it is missing (``niva.jobs.prepare``): data generated once with the job's own line, a
checkpoint trained in this process, and a policy that never trains."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest
import torch

from niva.errors import NivaError
from niva.jobs import prepare


def _said(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.name == "niva.jobs.prepare"]


def test_missing_synthetic_split_is_generated_once_with_the_jobs_note(tmp_path, caplog):
    data = tmp_path / "synth"
    with caplog.at_level(logging.INFO, logger="niva.jobs.prepare"):
        prepare.ensure_synthetic_data(data, ["validation"], note="no data: generating it", profile="tiny",
                                      progress=False)
        assert _said(caplog) == ["no data: generating it"]
        assert all(prepare.has_shards(data, split) for split in ("training", "validation", "testing"))
        caplog.clear()
        prepare.ensure_synthetic_data(data, ["validation", "testing"], note="again", profile="tiny", progress=False)
        assert _said(caplog) == []  # present: reused, nothing said


def test_missing_default_checkpoint_is_trained_in_this_process(tmp_path, monkeypatch, caplog):
    """As ``niva train --profile cpu --resume``: same provenance command, the caller's threads and RNG restored."""
    import niva.model.provenance as provenance
    import niva.model.train as train_module

    target = tmp_path / "checkpoints" / "niva_cpu" / "last.pt"
    monkeypatch.setattr(provenance, "SHIPPED_CHECKPOINT", tmp_path / "models" / "absent.pt")
    monkeypatch.setattr(provenance, "DEFAULT_CPU_CHECKPOINT", target)
    monkeypatch.setattr(prepare, "ensure_synthetic_cache", lambda *a, **k: {"training": "T", "validation": "V"})
    calls = []

    def fake_train(cfg, **kwargs):
        calls.append((cfg, kwargs))
        torch.set_num_threads(1)
        torch.rand(3)  # moves the global random stream
        return train_module.TrainResult(str(target), 10, 1, 0.5, 2.0, 0, "cpu_peak_rss_delta")

    monkeypatch.setattr(train_module, "train", fake_train)
    threads, before = torch.get_num_threads(), torch.get_rng_state()
    with caplog.at_level(logging.INFO, logger="niva.jobs.prepare"):
        assert prepare.ensure_default_checkpoint(progress=False) == target
    (cfg, kwargs), = calls
    assert cfg == train_module.NivaConfig.profile("cpu") and kwargs["resume"] and kwargs["out_dir"] == target.parent
    assert (kwargs["train_cache"], kwargs["val_cache"]) == ("T", "V")
    assert kwargs["provenance"]["command"] == "niva train --profile cpu --resume --no-progress"
    assert torch.get_num_threads() == threads and torch.equal(torch.get_rng_state(), before)
    said = _said(caplog)
    assert said[0].startswith(f"niva policy: no finished checkpoint at {target}; "
                              "training the default CPU profile first")
    assert any(f"checkpoint: {target}" in line for line in said)


def test_the_policy_never_trains_a_missing_checkpoint_is_one_error(tmp_path):
    from niva.sim.registry import get_policy

    with pytest.raises(FileNotFoundError) as caught:
        get_policy("niva", checkpoint=str(Path(tmp_path) / "missing.pt"))
    assert isinstance(caught.value, NivaError) and "no NIVA checkpoint there" in str(caught.value)
