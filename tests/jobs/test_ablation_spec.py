"""The ablation job spec: profiles merge, every bad field is named with its file, cells and keys are stable."""

from __future__ import annotations

import dataclasses
import textwrap
from pathlib import Path

import pytest

from niva.jobs.ablation import cell_fingerprint, model_key, plan_cells
from niva.jobs.ablation_spec import DataSpec, EvalSpec, SpecError, load_spec
from niva.jobs.ablation_stages import niva_config_for
from niva.model.early_stop import PlateauRule

SPECS = Path(__file__).resolve().parents[2] / "bench" / "ablations"

BASE = """
name: mini
grid:
  eval.n_map: [8, 16]
  eval.n_agent: [2]
seeds: [0]
train: {profile: tiny, max_steps: 10}
eval: {rollouts: 4, engine: fast}
report: {metrics: [realism_meta_metric, min_ade], published: neighbors}
profiles:
  quick: {eval: {rollouts: 2}}
  paper:
    data: {source: womd, womd_dir: "${WOMD}"}
"""


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "spec.yaml"
    path.write_text(textwrap.dedent(text))
    return path


@pytest.mark.parametrize("job", ["neighbors", "data_ratio", "blocks"])
def test_shipped_specs_resolve_for_every_profile(job, monkeypatch):
    monkeypatch.setenv("WOMD", "/data/womd")
    quick = load_spec(SPECS / f"{job}.yaml", profile="quick")
    paper = load_spec(SPECS / f"{job}.yaml", profile="paper")
    standard = load_spec(SPECS / f"{job}.yaml", profile="standard")
    assert quick.name == paper.name == standard.name == job
    assert len({quick.spec_hash(), paper.spec_hash(), standard.spec_hash()}) == 3
    assert quick.data.source == "synth" and paper.data.source == "womd"
    assert paper.data.womd_dir == "/data/womd"
    assert quick.spec_hash() != paper.spec_hash()
    assert quick.report.published == job


def test_profile_overrides_are_deep_merged(tmp_path):
    spec = load_spec(write(tmp_path, BASE), profile="quick")
    assert spec.eval.rollouts == 2  # overridden
    assert spec.eval.engine == "fast"  # kept from the base
    assert spec.train.max_steps == 10


def test_seeds_option_replaces_the_spec_seeds(tmp_path):
    spec = load_spec(write(tmp_path, BASE), seeds=[3, 4])
    assert spec.seeds == (3, 4)
    assert [c.key for c in plan_cells(spec)] == [
        "n_map=8__n_agent=2__seed=3", "n_map=8__n_agent=2__seed=4",
        "n_map=16__n_agent=2__seed=3", "n_map=16__n_agent=2__seed=4",
    ]


def test_missing_environment_variable_names_field_and_variable(tmp_path, monkeypatch):
    monkeypatch.delenv("WOMD", raising=False)
    with pytest.raises(SpecError, match=r"spec\.yaml: data\.womd_dir: needs the environment variable WOMD"):
        load_spec(write(tmp_path, BASE), profile="paper")


@pytest.mark.parametrize(
    "edit, message",
    [
        (("quick: {eval: {rollouts: 2}}", "quick: {eval: {rollouts: 0}}"),
         r"eval\.rollouts: expected an integer >= 1"),
        (("eval: {rollouts: 4, engine: fast}", "eval: {rollouts: 4, engine: fastest}"),
         r"eval\.engine: expected one of"),
        (("eval: {rollouts: 4, engine: fast}", "eval: {rollouts: 4, rolouts: 3}"), r"eval\.rolouts: unknown field"),
        (("eval.n_map: [8, 16]", "eval.n_blocks: [1, 2]"), r"grid\.eval\.n_blocks: the evaluation stage varies only"),
        (("eval.n_map: [8, 16]", "train.data_ratio: [0.5, 2]"),
         r"grid\.train\.data_ratio\[1\]: a data ratio is a fraction"),
        (("eval.n_map: [8, 16]", "eval.n_map: [8, 8]"), r"grid\.eval\.n_map: duplicate values"),
        (("metrics: [realism_meta_metric, min_ade]", "metrics: [realism]"),
         r"report\.metrics\[0\]: unknown metric 'realism'"),
        (("published: neighbors", "published: nope"), r"report\.published: no published table 'nope'"),
        (("seeds: [0]", "seeds: [0, 0]"), r"seeds: duplicate seeds"),
        (("name: mini", "name: mini job"), r"name: use letters"),
        (("max_steps: 10}", "max_steps: 10, tensorboard: 'yes'}"), r"train\.tensorboard: expected true or false"),
        (("max_steps: 10}", "max_steps: 10, epochs: 0}"), r"train\.epochs: expected a positive number"),
        (("max_steps: 10}", "max_steps: 10, config: [1]}"), r"train\.config: expected a mapping, got list"),
    ],
)
def test_invalid_fields_are_named(tmp_path, edit, message):
    old, new = edit
    assert old in BASE
    with pytest.raises(SpecError, match=message):
        load_spec(write(tmp_path, BASE.replace(old, new)))


def test_absent_fields_take_the_dataclass_defaults(tmp_path):
    spec = load_spec(write(tmp_path, BASE))
    assert spec.data == DataSpec()
    assert spec.eval == dataclasses.replace(EvalSpec(), rollouts=2, engine="fast")
    assert spec.report.plot_x == "eval.n_map" and spec.report.plot_metrics == spec.report.metrics


def test_unknown_profile_lists_the_defined_ones(tmp_path):
    with pytest.raises(SpecError, match=r"profiles: no profile 'fast'; this spec defines \['paper', 'quick'\]"):
        load_spec(write(tmp_path, BASE), profile="fast")


def test_swept_field_cannot_also_be_set(tmp_path):
    text = BASE.replace("eval.n_map: [8, 16]", "train.n_blocks: [1, 2]").replace(
        "train: {profile: tiny, max_steps: 10}", "train: {profile: tiny, config: {n_blocks: 3}}")
    with pytest.raises(SpecError, match=r"train\.config\.n_blocks: is swept by grid\.train\.n_blocks"):
        load_spec(write(tmp_path, text))


def test_eval_axes_share_one_model_and_train_axes_do_not(tmp_path):
    spec = load_spec(write(tmp_path, BASE))
    cells = plan_cells(spec)
    assert len({model_key(spec, c) for c in cells}) == 1
    assert len({cell_fingerprint(spec, c) for c in cells}) == len(cells)
    blocks = load_spec(write(tmp_path, BASE.replace("eval.n_map: [8, 16]", "train.n_blocks: [1, 2]")))
    assert len({model_key(blocks, c) for c in plan_cells(blocks)}) == 2


def test_changing_evaluation_settings_changes_cells_but_not_models(tmp_path):
    a = load_spec(write(tmp_path, BASE))
    b = load_spec(write(tmp_path, BASE.replace("quick: {eval: {rollouts: 2}}", "quick: {eval: {rollouts: 3}}")))
    cell = plan_cells(a)[0]
    assert model_key(a, cell) == model_key(b, cell)
    assert cell_fingerprint(a, cell) != cell_fingerprint(b, cell)


def test_evaluation_data_is_part_of_a_cell_but_not_of_its_model(tmp_path):
    old = "quick: {eval: {rollouts: 2}}"
    a = load_spec(write(tmp_path, BASE.replace(old, "quick: {data: {max_val_scenarios: 4}}")))
    b = load_spec(write(tmp_path, BASE.replace(old, "quick: {data: {max_val_scenarios: 6}}")))
    cell = plan_cells(a)[0]
    assert model_key(a, cell) == model_key(b, cell)
    assert cell_fingerprint(a, cell) != cell_fingerprint(b, cell)


# The standard profile's cells: (cell key, model key, first 16 hex of the cell fingerprint). A change here means
# every standard-profile result (and trained model) of the old fingerprint is recomputed: make it on purpose.
STANDARD_GOLDEN = {
    "neighbors": [
        ("n_map=8__n_agent=2__seed=0", "blocks=1_ratio=1_seed=0_778ceff70973", "8c248006aa1df173"),
        ("n_map=8__n_agent=2__seed=1", "blocks=1_ratio=1_seed=1_59c7578459c9", "2096186192329c43"),
        ("n_map=8__n_agent=4__seed=0", "blocks=1_ratio=1_seed=0_778ceff70973", "53361b5f6b73acbf"),
        ("n_map=8__n_agent=4__seed=1", "blocks=1_ratio=1_seed=1_59c7578459c9", "e81cee3549f319b9"),
        ("n_map=16__n_agent=2__seed=0", "blocks=1_ratio=1_seed=0_778ceff70973", "b311ff1db143b179"),
        ("n_map=16__n_agent=2__seed=1", "blocks=1_ratio=1_seed=1_59c7578459c9", "49907b4b9075f994"),
        ("n_map=16__n_agent=4__seed=0", "blocks=1_ratio=1_seed=0_778ceff70973", "c0aa9db7cbbce505"),
        ("n_map=16__n_agent=4__seed=1", "blocks=1_ratio=1_seed=1_59c7578459c9", "d19397096fc0c8bf"),
        ("n_map=32__n_agent=2__seed=0", "blocks=1_ratio=1_seed=0_778ceff70973", "6d4e45876d3a7d73"),
        ("n_map=32__n_agent=2__seed=1", "blocks=1_ratio=1_seed=1_59c7578459c9", "46faa783238f5411"),
        ("n_map=32__n_agent=4__seed=0", "blocks=1_ratio=1_seed=0_778ceff70973", "b7c4e641d58e04fa"),
        ("n_map=32__n_agent=4__seed=1", "blocks=1_ratio=1_seed=1_59c7578459c9", "1085dbfcfacd138f"),
    ],
    "data_ratio": [
        ("data_ratio=0.01__seed=0", "blocks=1_ratio=0.01_seed=0_5bb60bf8c563", "daf58482939d8cf7"),
        ("data_ratio=0.01__seed=1", "blocks=1_ratio=0.01_seed=1_d171a0a7dbde", "36807f8d8720fb24"),
        ("data_ratio=0.1__seed=0", "blocks=1_ratio=0.1_seed=0_dccabb1f6642", "311f3e54491f6de8"),
        ("data_ratio=0.1__seed=1", "blocks=1_ratio=0.1_seed=1_bb9e4c3a6410", "c773690607315c99"),
        ("data_ratio=0.2__seed=0", "blocks=1_ratio=0.2_seed=0_2313863f7ab6", "9abb0891bab951c1"),
        ("data_ratio=0.2__seed=1", "blocks=1_ratio=0.2_seed=1_7adb549ab7bd", "5767f278bfa88b3f"),
        ("data_ratio=1__seed=0", "blocks=1_ratio=1_seed=0_778ceff70973", "e93ca74e7cec81e1"),
        ("data_ratio=1__seed=1", "blocks=1_ratio=1_seed=1_59c7578459c9", "5d0f72ad2f7b2633"),
    ],
    "blocks": [
        ("n_blocks=1__seed=0", "blocks=1_ratio=1_seed=0_778ceff70973", "e93ca74e7cec81e1"),
        ("n_blocks=1__seed=1", "blocks=1_ratio=1_seed=1_59c7578459c9", "5d0f72ad2f7b2633"),
        ("n_blocks=2__seed=0", "blocks=2_ratio=1_seed=0_024867083f31", "2b99001e97980ad5"),
        ("n_blocks=2__seed=1", "blocks=2_ratio=1_seed=1_cefb3faaefd8", "1cb5e0af98f7bb63"),
        ("n_blocks=3__seed=0", "blocks=3_ratio=1_seed=0_8f58264e72e3", "6a8422c445869388"),
        ("n_blocks=3__seed=1", "blocks=3_ratio=1_seed=1_ac1ec7ec1ed6", "791a63b76defb166"),
    ],
}


@pytest.mark.parametrize("job", ["neighbors", "data_ratio", "blocks"])
def test_standard_profile_is_valid_and_measures_enough(job):
    spec = load_spec(SPECS / f"{job}.yaml", profile="standard")
    assert spec.data.source == "synth" and spec.data.max_val_scenarios is None  # all 64 validation scenarios
    assert spec.eval.rollouts == 32 and len(spec.seeds) >= 2
    assert spec.train.profile == "cpu" and spec.train.validate
    assert spec.train.reuse_checkpoint == "models/niva_cpu_ablation.pt"
    assert spec.train.plateau_rule() == PlateauRule(min_delta=0.2, evals=3)
    assert spec.train.max_steps is None  # the cap is the CPU profile's own teacher-forced schedule
    # the ablations' sampling defaults and fine-tuning length, pinned: the committed ablation default's (the shipped
    # file until 2026-12-20), so that a change of the CPU profile does not retrain or re-rank the tables
    assert spec.train.config == {"sample_gap_brake": 0.0, "sample_lane_keep": 0.0, "sample_gap_heading": 180.0,
                                 "sample_red_light_brake": 0.0, "intention_labels": "none",
                                 "estep_likelihood_weight": 1.0, "estep_use_prior": False,
                                 "estep_goal_weight": 0.0, "finetune_steps": 300}
    assert spec.schedule.slots == 2 and spec.report.compare == ("realism_meta_metric", "min_ade")
    assert spec.train.ratio_budget == "epochs"  # the paper's setup


@pytest.mark.parametrize("job", ["neighbors", "data_ratio", "blocks"])
def test_standard_profile_cells_and_fingerprints_are_stable(job):
    spec = load_spec(SPECS / f"{job}.yaml", profile="standard")
    got = [(c.key, model_key(spec, c), cell_fingerprint(spec, c)[:16]) for c in plan_cells(spec)]
    assert got == STANDARD_GOLDEN[job]


def test_standard_jobs_share_the_default_model_and_its_evaluation():
    from niva.jobs.ablation import evaluation_fingerprint
    from niva.jobs.ablation_types import TrainedModel

    specs = {job: load_spec(SPECS / f"{job}.yaml", profile="standard") for job in STANDARD_GOLDEN}
    default = {"neighbors": "n_map=16__n_agent=4__seed=1", "data_ratio": "data_ratio=1__seed=1",
               "blocks": "n_blocks=1__seed=1"}
    model = TrainedModel("ckpt", 1, None, "", 0.0)
    keys, evals = set(), set()
    for job, spec in specs.items():
        cell = next(c for c in plan_cells(spec) if c.key == default[job])
        keys.add(model_key(spec, cell))
        evals.add(evaluation_fingerprint(spec, cell, model))
    assert len(keys) == 1 and len(evals) == 1
    # ... but the other neighbourhoods of the same model are evaluations of their own
    neighbors = specs["neighbors"]
    assert len({evaluation_fingerprint(neighbors, c, model) for c in plan_cells(neighbors)}) == 12


def test_quick_profile_keeps_its_models_and_every_ratio_its_steps():
    spec = load_spec(SPECS / "data_ratio.yaml", profile="quick")
    assert spec.train.ratio_budget == "steps" and spec.train.plateau_rule() is None
    assert {niva_config_for(spec, c).max_steps for c in plan_cells(spec)} == {150}
    standard = load_spec(SPECS / "data_ratio.yaml", profile="standard")
    steps = {c.key: niva_config_for(standard, c) for c in plan_cells(standard) if c.seed == 0}
    assert [(v.max_steps, v.finetune_steps, v.eval_every) for v in steps.values()] == [
        (16, 3, 2), (160, 30, 20), (320, 60, 40), (1600, 300, 200)]  # the same epochs: steps scale with the ratio


@pytest.mark.parametrize(
    "edit, message",
    [
        (("max_steps: 10}", "max_steps: 10, validate: true, plateau_min_delta: 0.1}"),
         r"train\.plateau_evals: the plateau rule needs both"),
        (("max_steps: 10}", "max_steps: 10, plateau_min_delta: 0.1, plateau_evals: 2}"),
         r"train\.validate: the plateau rule reads the validation NLL"),
        (("max_steps: 10}", "max_steps: 10, ratio_budget: samples}"), r"train\.ratio_budget: expected one of"),
        (("published: neighbors}", "published: neighbors, reference: {eval.n_map: 32, eval.n_agent: 2}}"),
         r"report\.reference\.eval\.n_map: 32 is not one of the grid's values"),
        (("published: neighbors}", "published: neighbors, reference: {eval.n_map: 8}}"),
         r"report\.reference: names one value for every grid axis"),
        (("published: neighbors}", "published: neighbors, compare: [kinematic_metrics]}"),
         r"report\.compare\[0\]: 'kinematic_metrics' must be one of report\.metrics"),
        (("quick: {eval: {rollouts: 2}}", "quick: {eval: {rollouts: 2}, schedule: {slots: 0}}"),
         r"schedule\.slots: expected an integer >= 1"),
    ],
)
def test_invalid_standard_options_are_named(tmp_path, edit, message):
    old, new = edit
    assert old in BASE
    with pytest.raises(SpecError, match=message):
        load_spec(write(tmp_path, BASE.replace(old, new)))


def test_budget_overrides_translate_between_step_and_epoch_schedules():
    from niva.jobs.ablation_budget import budget_overrides
    from niva.model.config import NivaConfig

    cpu, paper = NivaConfig.profile("cpu"), NivaConfig.profile("paper")
    assert budget_overrides(cpu, 1.0, "epochs") == {} and budget_overrides(cpu, 0.1, "steps") == {}
    assert budget_overrides(cpu, 0.1, "epochs") == {"max_steps": 160, "warmup_steps": 6, "finetune_steps": 90,
                                                    "eval_every": 20, "checkpoint_every": 10}
    assert budget_overrides(paper, 0.1, "epochs") == {}  # epoch-based: the trainer already scales the steps
    assert budget_overrides(paper, 0.1, "steps") == {"epochs": 200}
