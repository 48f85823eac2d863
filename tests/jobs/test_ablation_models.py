"""A cell whose model is the committed ablation default reuses models/niva_cpu_ablation.pt (decided by recorded
facts), and the runner schedules, shares and records around it - with stand-in stages, no training."""

from __future__ import annotations

import csv
import dataclasses
import json
from pathlib import Path

import pytest
from ablation_fixtures import FakeStages

from niva.jobs.ablation import plan_cells, run_job
from niva.jobs.ablation_models import reuse_mismatch, reuse_path, reused_model
from niva.jobs.ablation_spec import load_spec
from niva.model.early_stop import PlateauRule

ROOT = Path(__file__).resolve().parents[2]
SPECS = ROOT / "bench" / "ablations"
COMMITTED = ROOT / "models" / "niva_cpu_ablation.pt"


@pytest.fixture
def synth_dir(tmp_path):
    """A data folder whose manifest is the one the committed checkpoint was trained on (its fingerprint is the
    manifest's: ``niva.model.provenance.data_fingerprint``)."""
    prov = json.loads((ROOT / "models" / "niva_cpu_ablation.provenance.json").read_text())
    folder = tmp_path / "synth"
    folder.mkdir()
    (folder / "manifest.json").write_text(json.dumps(prov["data"]["manifest"]))
    return folder


def standard(job, synth_dir, *, profile="standard", **train):
    spec = load_spec(SPECS / f"{job}.yaml", profile=profile)
    return dataclasses.replace(spec, data=dataclasses.replace(spec.data, synth_dir=str(synth_dir)),
                               train=dataclasses.replace(spec.train, **train))


def cell(spec, key):
    return next(c for c in plan_cells(spec) if c.key == key)


@pytest.mark.parametrize("job, key", [("blocks", "n_blocks=1__seed=0"), ("data_ratio", "data_ratio=1__seed=0"),
                                      ("neighbors", "n_map=8__n_agent=2__seed=0"),
                                      ("neighbors", "n_map=32__n_agent=4__seed=0")])
def test_the_default_cell_of_every_standard_job_is_the_committed_checkpoint(job, key, synth_dir):
    spec = standard(job, synth_dir)
    assert reuse_path(spec) == COMMITTED
    model = reused_model(spec, cell(spec, key))
    assert model is not None and model.checkpoint == str(COMMITTED)
    assert model.num_parameters == 78_752 and model.info["source"] == "committed"
    assert model.info["steps"] == 1600 + 300


@pytest.mark.parametrize(
    "job, key, changes, why",
    [
        ("blocks", "n_blocks=1__seed=1", {}, "differs in seed"),
        ("blocks", "n_blocks=2__seed=0", {}, "differs in n_blocks"),
        ("data_ratio", "data_ratio=0.1__seed=0", {}, "differs in"),  # a tenth of the schedule
        ("blocks", "n_blocks=1__seed=0", {"device": "cuda"}, "trained on cpu, this cell trains on cuda"),
        ("blocks", "n_blocks=1__seed=0", {"plateau_min_delta": 1.0},
         "the plateau rule would have ended its teacher-forced stage at step 1400"),
    ],
)
def test_any_other_cell_is_trained(job, key, changes, why, synth_dir):
    spec = standard(job, synth_dir, **changes)
    assert why in reuse_mismatch(spec, cell(spec, key))
    assert reused_model(spec, cell(spec, key)) is None


def test_other_data_or_another_profile_is_not_the_committed_model(synth_dir, tmp_path):
    other = tmp_path / "other"
    other.mkdir()
    manifest = json.loads((synth_dir / "manifest.json").read_text())
    (other / "manifest.json").write_text(json.dumps({**manifest, "seed": 1}))
    spec = standard("blocks", other)
    assert "trained on synthetic data" in reuse_mismatch(spec, cell(spec, "n_blocks=1__seed=0"))
    quick = standard("blocks", synth_dir, profile="quick")  # 150 steps: another model
    assert "no checkpoint to reuse" in reuse_mismatch(quick, cell(quick, "n_blocks=1__seed=0"))
    quick = dataclasses.replace(quick, train=dataclasses.replace(quick.train, reuse_checkpoint=str(COMMITTED)))
    assert "differs in max_steps" in reuse_mismatch(quick, cell(quick, "n_blocks=1__seed=0"))
    assert PlateauRule(0.2, 3) == standard("blocks", synth_dir).train.plateau_rule()


def test_the_runner_reuses_the_committed_model_trains_the_rest_side_by_side_and_resumes(synth_dir, tmp_path):
    spec = standard("blocks", synth_dir)
    spec = dataclasses.replace(spec, grid={"train.n_blocks": (1, 2)})
    stages = FakeStages(tmp_path)
    out = tmp_path / "reports" / "blocks"
    result = run_job(spec, out, stages=stages, progress=False)
    assert sorted(stages.trained) == ["n_blocks=1__seed=1", "n_blocks=2__seed=0", "n_blocks=2__seed=1"]
    assert sorted(result.computed) == [c.key for c in plan_cells(spec)]
    default = json.loads((out / "cells" / "n_blocks=1__seed=0.json").read_text())
    assert default["train"]["checkpoint"] == str(COMMITTED)
    assert default["train"]["info"]["source"] == "committed"
    # its validation curve is the committed checkpoint's history; the rule is met at the cap
    assert default["train"]["info"]["stop"] == {"reason": "plateau", "pretrain_steps": 1600,
                                                "rule": PlateauRule(0.2, 3).describe()}
    assert [p["step"] for p in default["train"]["info"]["val_curve"]][:3] == [0, 200, 400]
    assert default["metrics"]["probe_peak_rss_mb"] == 50.0 and default["metrics"]["probe_peak_gpu_mb"] is None
    assert len(default["per_scenario"]) == 8
    table = (out / "table.md").read_text()
    assert "| 1 |" in table and "reference" in table and "Δ realism vs ref" in table
    with open(out / "curves.csv", newline="") as fh:
        curves = list(csv.DictReader(fh))
    assert {r["cell_key"] for r in curves} == {c.key for c in plan_cells(spec)}
    assert (out / "blocks_curves.png").is_file() and (out / "table.csv").is_file()
    with open(out / "scenarios.csv", newline="") as fh:
        assert len(list(csv.DictReader(fh))) == 8 * len(plan_cells(spec))

    again = FakeStages(tmp_path)
    rerun = run_job(spec, out, stages=again, progress=False)
    assert again.trained == [] and rerun.computed == []


def test_slots_start_the_longest_task_first_and_a_task_after_its_prerequisite():
    import threading
    import time

    from niva.jobs.ablation_schedule import Task, run_tasks

    started, finished, running, peak = [], [], [0], [0]
    lock = threading.Lock()

    def work(name, seconds):
        def run(needed):
            with lock:
                started.append((name, needed))
                running[0] += 1
                peak[0] = max(peak[0], running[0])
            time.sleep(seconds)
            with lock:
                running[0] -= 1
            return name

        return run

    tasks = [Task("model:short", work("model:short", 0.05), priority=1),
             Task("model:long", work("model:long", 0.2), priority=5),
             Task("cell:a", work("cell:a", 0.01), needs="model:short"),
             Task("cell:b", work("cell:b", 0.01), needs="model:long")]
    results = run_tasks(tasks, 2, lambda task, result: finished.append(task.key))
    assert [s[0] for s in started[:2]] == ["model:long", "model:short"] and peak[0] == 2
    assert ("cell:a", "model:short") in started and ("cell:b", "model:long") in started  # the prerequisite's result
    assert finished.index("cell:a") > finished.index("model:short") and finished[-1] == "cell:b"
    assert results["cell:b"] == "cell:b"


def test_a_failing_task_stops_the_schedule_and_is_raised():
    from niva.jobs.ablation_schedule import Task, run_tasks

    def boom(_):
        raise RuntimeError("training failed")

    ran = []
    tasks = [Task("model:x", boom), Task("cell:x", lambda _: ran.append("x"), needs="model:x")]
    with pytest.raises(RuntimeError, match="training failed"):
        run_tasks(tasks, 2, lambda task, result: None)
    assert ran == []
    with pytest.raises(ValueError, match="not scheduled"):
        run_tasks([Task("cell:y", lambda _: None, needs="model:y")], 2, lambda task, result: None)


def test_a_record_of_a_committed_file_is_stale_once_the_file_differs(tmp_path):
    from niva.jobs.ablation_models import file_sha256, file_unchanged

    old, new = tmp_path / "old.pt", tmp_path / "new.pt"
    old.write_bytes(b"the model of the tables")
    new.write_bytes(b"a retrained model")
    recorded = {"checkpoint": str(old), "info": {"file_sha256": file_sha256(str(old))}}
    assert file_unchanged(recorded)
    assert not file_unchanged({**recorded, "checkpoint": str(new)})  # the file at the recorded path was replaced
    assert file_unchanged({"checkpoint": str(new), "info": {}})  # a trained model records no file hash


def test_the_ablation_default_config_file_reproduces_the_committed_models_config():
    import yaml

    from niva.model.checkpoint import read_state
    from niva.model.config import NivaConfig
    from niva.model.provenance import config_fingerprint

    path = ROOT / "configs" / "ablation_default.yaml"
    cfg = NivaConfig.from_overrides("cpu", config_file=path)
    committed = NivaConfig.from_dict(read_state(COMMITTED)["config"])
    assert config_fingerprint(cfg) == config_fingerprint(committed)
    for job in ("blocks", "neighbors", "data_ratio"):  # the schedule every spec pins is the file's
        for profile in ("quick", "standard"):
            assert load_spec(SPECS / f"{job}.yaml", profile=profile).train.config == yaml.safe_load(path.read_text())
