"""Miniature versions of the three ablation jobs, run end to end with the real components.

Each miniature spec is the shipped job with a tiny model (``NivaConfig.profile("tiny")``, 2 optimiser steps),
the synthetic generator's ``tiny`` data set, 2 validation scenarios and 2 rollouts, scored by the fast engine.
Every output file is produced; the figures are real (small-budget) measurements, checked only for their
structure and consistency here, never against fixed values.
"""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import pytest
from ablation_fixtures import GRIDS, write_miniature_spec

from niva.jobs.ablation import plan_cells, run_job
from niva.jobs.ablation_spec import load_spec
from niva.jobs.ablation_stages import RealStages

OUTPUTS = ("results.csv", "table.md", "table.tex", "provenance.json")

class CountingStages(RealStages):
    """The real stages, counting how often each one runs (to check what resume skips)."""

    def __init__(self) -> None:
        self.trained: list[str] = []
        self.evaluated: list[str] = []

    def train(self, spec, cell, data, out_dir):
        self.trained.append(cell.key)
        return super().train(spec, cell, data, out_dir)

    def evaluate(self, spec, cell, data, model, work_dir, *, fingerprint, force=False):
        self.evaluated.append(cell.key)
        return super().evaluate(spec, cell, data, model, work_dir, fingerprint=fingerprint, force=force)


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    root = tmp_path_factory.mktemp("ablations")
    specs = {}
    for job in GRIDS:
        specs[job] = load_spec(write_miniature_spec(job, root))
    return root, specs


@pytest.fixture(scope="module")
def runs(workspace):
    root, specs = workspace
    out = {}
    for job, spec in specs.items():
        stages = CountingStages()
        result = run_job(spec, root / "reports" / job, stages=stages, progress=False)
        out[job] = (result, stages)
    return out


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.mark.parametrize("job", list(GRIDS))
def test_every_output_is_written(runs, job):
    result, _ = runs[job]
    for name in OUTPUTS + (f"{job}.png",):
        assert (result.out_dir / name).stat().st_size > 0, name
    rows = read_csv(result.out_dir / "results.csv")
    assert [r["cell_key"] for r in rows] == [c.key for c in plan_cells(result.spec)]
    for row in rows:
        assert row["status"] == "ok"
        realism = float(row["realism_meta_metric"])
        assert 0.0 <= realism <= 1.0
        assert float(row["min_ade"]) >= 0.0
        assert int(row["num_val_scenarios"]) == 2 and int(row["rollouts"]) == 2 and row["engine"] == "fast"
    prov = json.loads((result.out_dir / "provenance.json").read_text())
    assert prov["spec_hash"] == result.spec.spec_hash()
    assert prov["data_manifest"]["synth_manifest"]["profile"] == "tiny"
    assert [c["cell_key"] for c in prov["cells"]] == [r["cell_key"] for r in rows]
    assert all(c["wall_s"]["total"] > 0 for c in prov["cells"])
    assert "torch" in prov["packages"] and prov["machine"]["cpu_count"]
    table = (result.out_dir / "table.md").read_text()
    assert "[paper (WOMD val, published)]" in table


def test_neighbourhood_cells_share_one_trained_model(runs):
    result, stages = runs["neighbors"]
    assert len(stages.trained) == 1 and len(stages.evaluated) == 2
    rows = read_csv(result.out_dir / "results.csv")
    assert len({r["model_key"] for r in rows}) == 1
    assert all(float(r["ms_per_scenario"]) > 0 and float(r["cpu_ms_per_scenario"]) > 0 for r in rows)


def test_train_axes_train_one_model_each_and_reuse_identical_ones(runs):
    # data_ratio=1.0 and n_blocks=1 resolve to the neighbourhood job's model: trained once for all three jobs.
    shared = read_csv(runs["neighbors"][0].out_dir / "results.csv")[0]["model_key"]
    ratio_rows = read_csv(runs["data_ratio"][0].out_dir / "results.csv")
    block_rows = read_csv(runs["blocks"][0].out_dir / "results.csv")
    assert ratio_rows[1]["model_key"] == block_rows[0]["model_key"] == shared
    assert runs["data_ratio"][1].trained == ["data_ratio=0.5__seed=0"]
    assert runs["blocks"][1].trained == ["n_blocks=2__seed=0"]
    # ... and evaluated once: the tiny model's own neighbourhood is N_map 8 x N_agent 2, so the 100 % cell and the
    # 1-block cell share that neighbourhood cell's evaluation (same model, same settings, same numbers)
    assert runs["data_ratio"][1].evaluated == ["data_ratio=0.5__seed=0"]
    assert runs["blocks"][1].evaluated == ["n_blocks=2__seed=0"]
    first = read_csv(runs["neighbors"][0].out_dir / "results.csv")[0]
    for job, key in (("data_ratio", "data_ratio=1__seed=0"), ("blocks", "n_blocks=1__seed=0")):
        cell = json.loads((runs[job][0].out_dir / "cells" / f"{key}.json").read_text())
        assert cell["evaluation"]["shared_from"] == "neighbors/n_map=8__n_agent=2__seed=0"
        assert cell["metrics"]["realism_meta_metric"] == float(first["realism_meta_metric"])


def test_blocks_record_parameters_and_measured_memory(runs):
    rows = read_csv(runs["blocks"][0].out_dir / "results.csv")
    params = [int(r["num_parameters"]) for r in rows]
    assert params[1] > params[0]  # a second adaptive-norm block adds parameters
    assert all(float(r["peak_train_memory_mb"]) > 0 for r in rows)
    assert {r["memory_measure"] for r in rows} <= {"cpu_peak_rss_delta", "cuda_max_memory_allocated"}


def test_resume_skips_finished_cells_and_continues_a_killed_job(runs, workspace):
    result, _ = runs["neighbors"]
    spec, out = result.spec, result.out_dir
    again = CountingStages()
    rerun = run_job(spec, out, stages=again, progress=False)
    assert again.trained == [] and again.evaluated == [] and rerun.computed == []
    assert (out / "results.csv").read_text() == (result.out_dir / "results.csv").read_text()

    # A job killed after its first cell: the finished cell is kept, a rerun computes only the other one. (Its
    # evaluations are gone too, as they would be: the shared evaluation cache holds only finished ones.)
    keys = [c.key for c in plan_cells(spec)]
    for key in keys:
        (out / "cells" / f"{key}.json").unlink()
    shutil.rmtree(out.parent / "_evals")

    class Killed(Exception):
        pass

    def kill(record):
        raise Killed(record["cell_key"])

    with pytest.raises(Killed):
        run_job(spec, out, stages=CountingStages(), progress=False, on_cell=kill)
    assert (out / "cells" / f"{keys[0]}.json").is_file()
    assert not (out / "cells" / f"{keys[1]}.json").exists()
    resumed = CountingStages()
    final = run_job(spec, out, stages=resumed, progress=False)
    assert resumed.evaluated == [keys[1]] and resumed.trained == []  # the model came from the cache
    assert final.reused == [keys[0]] and final.computed == [keys[1]]


def test_force_recomputes_every_cell(runs):
    result, _ = runs["blocks"]
    forced = CountingStages()
    run_job(result.spec, result.out_dir, stages=forced, force=True, progress=False, write_reports=False)
    assert forced.evaluated == [c.key for c in plan_cells(result.spec)]
    assert forced.trained == forced.evaluated


def test_cli_lists_cells_and_rebuilds_reports_from_finished_cells(runs, capsys):
    from niva.cli import main

    result, _ = runs["data_ratio"]
    spec_path, out = result.spec.source, result.out_dir
    assert main(["ablation", spec_path, "--out", str(out), "--list"]) == 0
    listing = capsys.readouterr().out
    assert "2 of 2 cells finished" in listing and "data_ratio=0.5__seed=0" in listing
    (out / "table.md").unlink()
    (out / "results.csv").unlink()
    assert main(["ablation", spec_path, "--out", str(out), "--report-only"]) == 0
    assert (out / "table.md").is_file() and len(read_csv(out / "results.csv")) == 2


def test_cli_names_the_bad_field(tmp_path, capsys):
    from niva.cli import main

    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\ngrid: {eval.n_map: [8]}\neval: {rollouts: many}\nprofiles: {quick: {}}\n")
    assert main(["ablation", str(bad)]) == 2
    assert "bad.yaml: eval.rollouts: expected an integer >= 1, got 'many'" in capsys.readouterr().err
