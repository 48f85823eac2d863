"""The ablation table's statistics on fixtures with a known answer: an effect is found, a null is not, the seeds'
spread is in the interval, and the verdict reads each metric in its own direction."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from niva.jobs import ablation_stats as st
from niva.jobs.ablation_report import render_markdown
from niva.jobs.ablation_spec import load_spec
from niva.jobs.ablation_summary import summarise_grid

SPECS = Path(__file__).resolve().parents[2] / "bench" / "ablations"
S, K = 64, 2  # the standard profile's 64 validation scenarios x 2 seeds


@pytest.fixture
def reference():
    """Per-(scenario, seed) realism of a reference row: scenario difficulty (sd 0.05) + seed noise (sd 0.01)."""
    rng = np.random.default_rng(0)
    return 0.7 + rng.normal(0, 0.05, size=(S, 1)) + rng.normal(0, 0.01, size=(S, K))


def test_a_known_effect_is_found_although_the_rows_intervals_overlap(reference):
    rng = np.random.default_rng(1)
    row = reference + 0.01 + rng.normal(0, 0.004, size=(S, K))  # +0.01 on every scenario, small noise
    a, b = st.bootstrap_interval(row), st.bootstrap_interval(reference)
    assert a.lo < b.hi  # unpaired, the two intervals overlap (scenario difficulty dominates) ...
    diff = st.paired_difference(row, reference)
    assert diff.lo > 0 and diff.value == pytest.approx(0.01, abs=0.002)  # ... paired, the effect is clear
    assert st.verdict(diff, "realism_meta_metric") == st.BETTER
    assert st.verdict(st.paired_difference(reference, row), "realism_meta_metric") == st.WORSE
    assert (diff.method, diff.n_scenarios, diff.n_seeds) == ("bootstrap", S, K)


def test_a_known_null_gives_no_verdict_and_the_interval_covers_zero(reference):
    noise = np.random.default_rng(2).normal(0, 0.01, size=(S, K))
    row = reference + noise - noise.mean()  # differences with mean exactly 0
    diff = st.paired_difference(row, reference)
    assert diff.value == pytest.approx(0.0, abs=1e-12)
    assert diff.lo < 0 < diff.hi
    assert st.verdict(diff, "realism_meta_metric") == st.NO_DIFFERENCE
    assert st.verdict(diff, "min_ade") == st.NO_DIFFERENCE


def test_the_seed_to_seed_spread_is_in_the_interval():
    # seed 0 is better by 0.05 on every scenario, seed 1 worse by 0.05: the mean is 0, and only resampling the
    # seeds shows that one more seed could move it by up to 0.05 either way
    diff = np.concatenate([np.full((S, 1), 0.05), np.full((S, 1), -0.05)], axis=1)
    interval = st.bootstrap_interval(diff)
    assert interval.value == pytest.approx(0.0)
    assert interval.lo == pytest.approx(-0.05) and interval.hi == pytest.approx(0.05)
    assert st.verdict(interval, "realism_meta_metric") == st.NO_DIFFERENCE


def test_intervals_are_seeded_and_skip_incomplete_scenarios(reference):
    assert st.bootstrap_interval(reference) == st.bootstrap_interval(reference)
    holey = reference.copy()
    holey[3, 1] = np.nan
    assert st.bootstrap_interval(holey).n_scenarios == S - 1
    assert st.bootstrap_interval(reference[:1]) is None  # one scenario: nothing to resample
    assert st.paired_difference(reference, reference[:, :1]) is None  # different seeds: not paired


@pytest.mark.parametrize(
    "metric, lo, hi, expected",
    [
        ("realism_meta_metric", 0.01, 0.03, st.BETTER),
        ("realism_meta_metric", -0.03, -0.01, st.WORSE),
        ("min_ade", -0.3, -0.1, st.BETTER),  # lower minADE is better
        ("min_ade", 0.1, 0.3, st.WORSE),
        ("simulated_collision_rate", -0.02, -0.001, st.BETTER),
        ("ms_per_scenario", 10.0, 20.0, st.WORSE),
        ("min_ade", -0.1, 0.1, st.NO_DIFFERENCE),
        ("realism_meta_metric", 0.0, 0.02, st.NO_DIFFERENCE),  # touching 0 is not excluding it
        ("num_parameters", 10.0, 20.0, None),  # no better direction
    ],
)
def test_verdict_reads_each_metric_in_its_direction(metric, lo, hi, expected):
    assert st.verdict(st.Interval((lo + hi) / 2, lo, hi, "bootstrap", S, K), metric) == expected


def test_no_interval_no_verdict():
    assert st.verdict(None, "realism_meta_metric") is None
    assert st.verdict(st.Interval(0.1, None, None, "none", 0, 1), "realism_meta_metric") is None


def test_seed_interval_is_a_t_interval():
    interval = st.seed_interval(np.array([0.50, 0.52]))
    assert interval.method == "t" and interval.lo == pytest.approx(0.51 - 12.7062 * 0.01, abs=1e-4)
    assert st.seed_interval(np.array([0.5])).has_interval is False
    assert st.seed_interval(np.array([np.nan])) is None


def test_the_table_gets_intervals_differences_and_verdicts_from_scenario_rows(reference):
    """blocks (standard profile) on a fixture: 2 blocks better by 0.02 realism, 3 blocks the same as 1."""
    spec = load_spec(SPECS / "blocks.yaml", profile="standard")
    spec = dataclasses.replace(spec, report=dataclasses.replace(spec.report, metrics=("realism_meta_metric",
                                                                                      "min_ade", "num_parameters"),
                                                                compare=("realism_meta_metric", "min_ade")))
    shift = {1: 0.0, 2: 0.02, 3: 0.0}
    rows, scenarios = [], []
    for blocks in (1, 2, 3):
        for seed in range(K):
            key = f"n_blocks={blocks}__seed={seed}"
            values = reference[:, seed] + shift[blocks]
            rows.append({"job": "blocks", "profile": "fixture", "cell_key": key, "seed": seed, "status": "ok",
                         "n_blocks": blocks, "realism_meta_metric": float(values.mean()), "min_ade": 2.0,
                         "num_parameters": 1000 * blocks})
            scenarios += [{"job": "blocks", "cell_key": key, "seed": seed, "scenario_id": f"s{i:02d}",
                           "realism_meta_metric": float(v), "min_ade": 2.0} for i, v in enumerate(values)]
    points = {p.key: p for p in summarise_grid(spec, rows, scenarios)}
    assert points[(1,)].is_reference and points[(1,)].differences["realism_meta_metric"] is None
    assert points[(2,)].verdicts["realism_meta_metric"] == st.BETTER
    assert points[(2,)].differences["realism_meta_metric"].value == pytest.approx(0.02)
    assert points[(3,)].verdicts["realism_meta_metric"] == st.NO_DIFFERENCE
    assert points[(2,)].cells["realism_meta_metric"].method == "bootstrap"
    assert points[(2,)].cells["num_parameters"].method == "exact"
    md = render_markdown(spec, rows, scenarios)
    assert "| 2 | 0.7" in md and "| better |" in md and "no detectable difference at this budget" in md


def test_per_scenario_buckets_average_to_the_official_dataset_buckets():
    from niva.wosac.aggregate import METRIC_FIELDS, bucket_values, dataset_means, scenario_buckets
    from niva.wosac.config import load_metrics_config

    rng = np.random.default_rng(3)
    records = [{"scenario_id": f"s{i}", **{f: float(rng.uniform(0.1, 0.9)) for f in METRIC_FIELDS}} for i in range(5)]
    config = load_metrics_config("2024")
    per = scenario_buckets(config, records)
    whole = bucket_values(config, dataset_means(records))
    assert list(per) == [f"s{i}" for i in range(5)]
    for bucket, value in whole.items():
        assert np.mean([per[s][bucket] for s in per]) == pytest.approx(value, abs=1e-12)
