"""Dataset aggregation of per-scenario WOSAC metrics: means, leaderboard buckets, bootstrap confidence intervals.

The point estimates are exactly the official ones: ``metrics.aggregate_scenario_metrics`` (``np.mean`` of every
field over scenarios) followed by ``metrics.aggregate_metrics_to_buckets`` (weight-normalised means of the bucket
likelihoods). Both are a few lines of arithmetic on floats, so they are computed here in numpy - no TensorFlow in
the reporting process - and the tests hold them to the package's own functions.

Confidence intervals: percentile bootstrap over scenarios (the unit the challenge averages over), seeded. Every
bucket is a linear function of the field means, so each resample's buckets come from that resample's means.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from waymo_open_dataset.protos import sim_agents_metrics_pb2

# Every numeric field of the official per-scenario proto, in proto order (the per-scenario contract).
METRIC_FIELDS: tuple[str, ...] = tuple(
    f.name for f in sim_agents_metrics_pb2.SimAgentMetrics.DESCRIPTOR.fields if f.name != "scenario_id"
)
# The likelihood features of each leaderboard bucket (as ``metrics._METRIC_FIELD_NAMES_BY_BUCKET``; tests check).
BUCKET_FEATURES: dict[str, tuple[str, ...]] = {
    "kinematic": ("linear_speed", "linear_acceleration", "angular_speed", "angular_acceleration"),
    "interactive": ("distance_to_nearest_object", "collision_indication", "time_to_collision"),
    "map_based": ("distance_to_road_edge", "offroad_indication", "traffic_light_violation"),
}
# The official SimAgentsBucketedMetrics names, in proto order: the keys of metrics.json and of the tables.
BUCKET_NAMES: tuple[str, ...] = tuple(
    f.name for f in sim_agents_metrics_pb2.SimAgentsBucketedMetrics.DESCRIPTOR.fields
)
# Bucket names that are plain copies of a field mean.
_COPIED = {
    "realism_meta_metric": "metametric",
    "min_ade": "min_average_displacement_error",
    "simulated_collision_rate": "simulated_collision_rate",
    "simulated_offroad_rate": "simulated_offroad_rate",
    "simulated_traffic_light_violation_rate": "simulated_traffic_light_violation_rate",
}


def field_matrix(records: Sequence[Mapping[str, Any]]) -> np.ndarray:
    """[n_scenarios, n_fields] float64 in ``METRIC_FIELDS`` order; a missing field is an error naming the scenario."""
    rows = []
    for r in records:
        missing = [f for f in METRIC_FIELDS if f not in r]
        if missing:
            raise KeyError(f"scenario {r.get('scenario_id')!r}: per-scenario metrics lack {missing}")
        rows.append([float(r[f]) for f in METRIC_FIELDS])
    return np.asarray(rows, dtype=np.float64).reshape(len(rows), len(METRIC_FIELDS))


def dataset_means(records: Sequence[Mapping[str, Any]]) -> dict[str, float]:
    """Each field averaged over scenarios, as ``metrics.aggregate_scenario_metrics`` does (NaN propagates)."""
    if not records:
        raise ValueError("no per-scenario metrics to aggregate")
    means = field_matrix(records).mean(axis=0)
    return dict(zip(METRIC_FIELDS, means.tolist()))


def _bucket_weights(config) -> dict[str, np.ndarray]:
    """Per bucket, a weight vector over ``METRIC_FIELDS`` normalised to sum 1 (the config's metametric weights)."""
    out = {}
    for bucket, features in BUCKET_FEATURES.items():
        w = np.zeros(len(METRIC_FIELDS))
        total = 0.0
        for feature in features:
            weight = getattr(config, feature).metametric_weight
            w[METRIC_FIELDS.index(feature + "_likelihood")] = weight
            total += weight
        if total == 0:
            raise ValueError(f"the {bucket} bucket's weight sum is zero: check the metrics config")
        out[bucket] = w / total
    return out


def buckets_from_means(config, means: np.ndarray) -> np.ndarray:
    """[..., n_fields] means -> [..., n_buckets] in ``BUCKET_NAMES`` order (as ``aggregate_metrics_to_buckets``)."""
    weights = _bucket_weights(config)
    cols = []
    for name in BUCKET_NAMES:
        if name in _COPIED:
            cols.append(means[..., METRIC_FIELDS.index(_COPIED[name])])
        else:
            cols.append(means @ weights[name.removesuffix("_metrics")])
    return np.stack(cols, axis=-1)


def bucket_values(config, field_means: Mapping[str, float]) -> dict[str, float]:
    """Official bucket values from dataset field means."""
    vec = np.asarray([field_means[f] for f in METRIC_FIELDS], dtype=np.float64)
    return dict(zip(BUCKET_NAMES, buckets_from_means(config, vec).tolist()))


def scenario_buckets(config, records: Sequence[Mapping[str, Any]]) -> dict[str, dict[str, float]]:
    """``scenario_id -> {bucket: value}`` from each scenario's own metrics. Every bucket is linear in the field
    means, so the mean of these over scenarios is :func:`bucket_values` of the dataset means (what paired
    per-scenario statistics need)."""
    values = buckets_from_means(config, field_matrix(records))
    return {str(r["scenario_id"]): dict(zip(BUCKET_NAMES, row.tolist(), strict=True))
            for r, row in zip(records, values, strict=True)}


def bootstrap_resample_means(matrix: np.ndarray, n_resamples: int = 1000, seed: int = 0) -> np.ndarray:
    """[n_resamples, n_fields] means of scenario resamples drawn with replacement (seeded, reproducible)."""
    n = matrix.shape[0]
    if n_resamples < 1 or n < 1:
        raise ValueError(f"bootstrap needs at least one resample and one scenario (got {n_resamples} resamples, "
                         f"{n} scenarios)")
    rng = np.random.default_rng(seed)
    out = np.empty((n_resamples, matrix.shape[1]))
    chunk = max(1, 2_000_000 // max(n, 1))  # bounded memory for 44k-scenario splits
    for start in range(0, n_resamples, chunk):
        stop = min(n_resamples, start + chunk)
        idx = rng.integers(0, n, size=(stop - start, n))
        out[start:stop] = matrix[idx].mean(axis=1)
    return out


def summarize(
    records: Sequence[Mapping[str, Any]], config, n_resamples: int = 1000, seed: int = 0, level: float = 0.95
) -> dict[str, Any]:
    """Buckets and field means, each ``{"value": v, "ci95": [lo, hi]}``, plus the bootstrap's settings."""
    matrix = field_matrix(records)
    if matrix.shape[0] == 0:
        raise ValueError("no per-scenario metrics to aggregate")
    means = matrix.mean(axis=0)
    boot = bootstrap_resample_means(matrix, n_resamples, seed)
    lo_q, hi_q = 100 * (1 - level) / 2, 100 * (1 + level) / 2

    def entries(values: np.ndarray, samples: np.ndarray, names: Sequence[str]) -> dict[str, dict[str, Any]]:
        lo = np.percentile(samples, lo_q, axis=0)
        hi = np.percentile(samples, hi_q, axis=0)
        return {
            name: {"value": float(v), "ci95": [float(a), float(b)]}
            for name, v, a, b in zip(names, values, lo, hi)
        }

    return {
        "buckets": entries(buckets_from_means(config, means), buckets_from_means(config, boot), BUCKET_NAMES),
        "fields": entries(means, boot, METRIC_FIELDS),
        "bootstrap": {"n_resamples": n_resamples, "seed": seed, "level": level, "unit": "scenario"},
    }


def max_field_differences(
    reference: Sequence[Mapping[str, Any]], other: Sequence[Mapping[str, Any]], key: str = "scenario_id"
) -> dict[str, dict[str, Any]]:
    """Per metric field, the largest |reference - other| over the rows both hold (matched by ``key``), and where.

    The one comparison behind parity evidence (``--engine both``, ``niva.wosac.fast.parity``): fields absent from
    the reference rows are skipped, NaN on both sides counts as equal, NaN on one side as an infinite difference.
    Returns ``{field: {"max_abs_diff", "scenario_id", "reference", "other"}}``.
    """
    by_key = {r[key]: r for r in other}
    common = [r for r in reference if r[key] in by_key]
    present = set(reference[0]) if reference else set()
    out: dict[str, dict[str, Any]] = {}
    for field in (f for f in METRIC_FIELDS if f in present):
        worst: dict[str, Any] = {"max_abs_diff": 0.0, "scenario_id": None, "reference": None, "other": None}
        for r in common:
            a, b = r.get(field), by_key[r[key]].get(field)
            if a is None or b is None:
                continue
            a, b = float(a), float(b)
            if math.isnan(a) and math.isnan(b):
                d = 0.0
            elif math.isnan(a) or math.isnan(b):
                d = math.inf
            else:
                d = abs(a - b)
            if worst["scenario_id"] is None or d > worst["max_abs_diff"]:
                worst = {"max_abs_diff": d, "scenario_id": r[key], "reference": a, "other": b}
        out[field] = worst
    return out
