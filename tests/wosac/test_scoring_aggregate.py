"""Aggregation, buckets and bootstrap CIs, held to the official package's own functions."""

from __future__ import annotations

import os

import numpy as np
import pytest

from niva.wosac.aggregate import (
    BUCKET_FEATURES,
    BUCKET_NAMES,
    METRIC_FIELDS,
    bucket_values,
    dataset_means,
    max_field_differences,
    summarize,
)
from niva.wosac.config import load_metrics_config


def _records(n: int, seed: int = 0) -> list[dict]:
    """Per-scenario dicts with plausible, varied values (likelihoods in (0, 1], ADEs in metres)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        rec = {"scenario_id": f"s{i}"}
        for f in METRIC_FIELDS:
            rec[f] = float(rng.uniform(0.5, 6.0) if "displacement" in f else rng.uniform(0.0, 1.0))
        out.append(rec)
    return out


@pytest.fixture(scope="module")
def official():
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
    from waymo_open_dataset.protos import sim_agents_metrics_pb2
    from waymo_open_dataset.wdl_limited.sim_agents_metrics import metrics

    return metrics, sim_agents_metrics_pb2


def test_bucket_features_are_the_packages(official):
    metrics, _ = official
    assert {k: list(v) for k, v in BUCKET_FEATURES.items()} == metrics._METRIC_FIELD_NAMES_BY_BUCKET


@pytest.mark.parametrize("config_name", ["2024", "2025"])
def test_means_and_buckets_match_the_package(official, config_name):
    metrics, pb2 = official
    config = load_metrics_config(config_name)
    records = _records(37, seed=1)
    protos = [pb2.SimAgentMetrics(**r) for r in records]
    # The package's own pipeline: aggregate_scenario_metrics, then aggregate_metrics_to_buckets.
    agg = metrics.aggregate_scenario_metrics(protos)
    ref = metrics.aggregate_metrics_to_buckets(config, agg)
    # Ours from the float32 values the protos hold (what the per-scenario records carry).
    ours_records = [{"scenario_id": p.scenario_id, **{f: float(getattr(p, f)) for f in METRIC_FIELDS}} for p in protos]
    means = dataset_means(ours_records)
    for f in METRIC_FIELDS:
        assert means[f] == pytest.approx(getattr(agg, f), rel=1e-6, abs=1e-7), f
    buckets = bucket_values(config, means)
    for name in BUCKET_NAMES:
        assert buckets[name] == pytest.approx(getattr(ref, name), rel=1e-6, abs=1e-7), name
    summary = summarize(ours_records, config, n_resamples=200)
    assert summary["buckets"]["realism_meta_metric"]["value"] == pytest.approx(ref.realism_meta_metric, rel=1e-6)


def test_the_two_configs_weight_the_map_bucket_differently():
    records = _records(20, seed=2)
    a = bucket_values(load_metrics_config("2024"), dataset_means(records))
    b = bucket_values(load_metrics_config("2025"), dataset_means(records))
    assert a["kinematic_metrics"] == pytest.approx(b["kinematic_metrics"])
    assert a["map_based_metrics"] != pytest.approx(b["map_based_metrics"])


def test_bootstrap_ci_contains_the_mean_and_shrinks_with_more_scenarios():
    config = load_metrics_config("2024")
    small = summarize(_records(20, seed=3), config, n_resamples=500, seed=0)
    large = summarize(_records(2000, seed=3), config, n_resamples=500, seed=0)
    for name in BUCKET_NAMES:
        for s in (small, large):
            lo, hi = s["buckets"][name]["ci95"]
            assert lo <= s["buckets"][name]["value"] <= hi, name
        w_small = np.diff(small["buckets"][name]["ci95"])[0]
        w_large = np.diff(large["buckets"][name]["ci95"])[0]
        assert w_large < 0.5 * w_small, name  # ~ 1/sqrt(100) = 0.1 expected
    # Seeded: the same records and seed give the same interval; another seed a (slightly) different one.
    again = summarize(_records(20, seed=3), config, n_resamples=500, seed=0)
    other = summarize(_records(20, seed=3), config, n_resamples=500, seed=1)
    assert again["buckets"] == small["buckets"]
    assert other["buckets"]["realism_meta_metric"]["ci95"] != small["buckets"]["realism_meta_metric"]["ci95"]


def test_ci_of_a_constant_field_is_a_point():
    records = _records(30, seed=4)
    for r in records:
        r["simulated_collision_rate"] = 0.25
    s = summarize(records, load_metrics_config("2024"), n_resamples=100)
    assert s["buckets"]["simulated_collision_rate"]["ci95"] == [0.25, 0.25]


def test_missing_field_names_the_scenario():
    records = _records(3)
    del records[1]["time_to_collision_likelihood"]
    with pytest.raises(KeyError, match="s1"):
        dataset_means(records)


def test_parity_reports_the_largest_difference_and_where():
    ref = _records(5, seed=5)
    other = [dict(r) for r in ref]
    other[3]["metametric"] += 0.01
    other[1]["metametric"] += 0.002
    diffs = max_field_differences(ref, other)
    assert diffs["metametric"]["scenario_id"] == "s3"
    assert diffs["metametric"]["max_abs_diff"] == pytest.approx(0.01)
    assert diffs["min_average_displacement_error"]["max_abs_diff"] == 0.0
