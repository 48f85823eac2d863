"""The numbers of an ablation table before formatting: per grid point each metric's mean and 95 % interval, and
for the compared metrics the paired difference to the reference row and its verdict.

Why a module between the files and the renderers: the markdown, LaTeX and CSV tables and the plot must show the
same intervals, and all of them must be rebuildable from the job's files alone - ``results.csv`` (one row per
cell) and ``scenarios.csv`` (one row per cell and validation scenario) - without rerunning anything.

Which interval a figure gets (``niva.jobs.ablation_stats``): a metric with per-scenario values (realism, the
buckets, minADE, the rates, wall ms per scenario) the two-stage bootstrap over scenarios x seeds; a figure measured
once per cell (CPU ms, peak memory, training time) a t-interval over seeds, none with one seed; the parameter
count is exact. Differences are paired on the seeds both rows have and the scenarios every one of those cells
scored; without per-scenario values, on the seeds (a t-interval of the per-seed differences, needs 2 seeds).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from niva.jobs import ablation_stats
from niva.jobs.ablation_spec import AblationSpec
from niva.jobs.ablation_stats import Interval

EXACT_METRICS = ("num_parameters",)
# Figures of the training side: they exist for a cell whose evaluation could not run (out of memory).
TRAINING_METRICS = ("num_parameters", "peak_train_memory_mb", "probe_peak_rss_mb", "probe_peak_gpu_mb",
                    "train_wall_s")


@dataclass
class GridPoint:
    """One row of the table: its axis values, its cells' rows, and the statistics."""

    key: tuple[Any, ...]
    rows: list[dict[str, Any]]
    is_reference: bool
    status: str | None  # when no seed produced metrics: what happened (e.g. "out of memory")
    cells: dict[str, Interval | None] = field(default_factory=dict)
    differences: dict[str, Interval | None] = field(default_factory=dict)
    verdicts: dict[str, str | None] = field(default_factory=dict)


def norm(value: Any) -> Any:
    """An axis value as a comparable key (1 and 1.0 are one grid point)."""
    return round(float(value), 9) if isinstance(value, (int, float)) and not isinstance(value, bool) else value


def axis_names(spec: AblationSpec) -> list[str]:
    return [a.split(".", 1)[1] for a in spec.grid]


def group_rows(rows: Sequence[dict[str, Any]], axes: Sequence[str]) -> list[tuple[tuple[Any, ...], list[dict]]]:
    """Rows grouped by grid point (the axes' short names), in first-seen order."""
    groups: dict[tuple[Any, ...], list[dict]] = {}
    for row in rows:
        groups.setdefault(tuple(row[a] for a in axes), []).append(row)
    return list(groups.items())


def status_text(rows: Sequence[dict[str, Any]]) -> str | None:
    """When no seed of a grid point produced metrics, what happened (e.g. out of memory), else None."""
    statuses = {r["status"] for r in rows}
    if "ok" in statuses:
        return None
    return ", ".join(sorted(s.replace("_", " ") for s in statuses))


def scenario_index(scenario_rows: Sequence[Mapping[str, Any]]) -> dict[str, dict[str, Mapping[str, Any]]]:
    """cell_key -> scenario_id -> that scenario's row of ``scenarios.csv``."""
    index: dict[str, dict[str, Mapping[str, Any]]] = {}
    for row in scenario_rows:
        index.setdefault(str(row["cell_key"]), {})[str(row["scenario_id"])] = row
    return index


def _finite(value: Any) -> float:
    return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else math.nan


def _matrix(cells: Sequence[dict[str, Any]], metric: str, index: Mapping[str, Mapping[str, Mapping[str, Any]]],
            scenario_ids: Sequence[str]) -> np.ndarray:
    """[scenarios, cells] values of ``metric`` (NaN where missing)."""
    return np.asarray([[_finite(index.get(c["cell_key"], {}).get(sid, {}).get(metric)) for c in cells]
                       for sid in scenario_ids], dtype=np.float64).reshape(len(scenario_ids), len(cells))


def _common_scenarios(cells: Sequence[dict[str, Any]], metric: str,
                      index: Mapping[str, Mapping[str, Mapping[str, Any]]]) -> list[str]:
    """The scenario ids every one of ``cells`` has a value of ``metric`` for (sorted)."""
    sets = [{sid for sid, row in index.get(c["cell_key"], {}).items() if math.isfinite(_finite(row.get(metric)))}
            for c in cells]
    return sorted(set.intersection(*sets)) if sets and all(sets) else []


def cell_interval(rows: Sequence[dict[str, Any]], metric: str, index, *, n_boot: int) -> Interval | None:
    """The interval of one table cell: bootstrap over scenarios x seeds where per-scenario values exist, else
    over seeds; the exact value for the parameter count."""
    if metric in EXACT_METRICS:
        values = [v for v in (_finite(r.get(metric)) for r in rows) if math.isfinite(v)]
        return Interval(values[0], None, None, "exact", 0, len(values)) if values else None
    ids = _common_scenarios(rows, metric, index) if rows else []
    if len(ids) >= 2:
        interval = ablation_stats.bootstrap_interval(_matrix(rows, metric, index, ids), n_boot=n_boot)
        if interval is not None:
            return interval
    return ablation_stats.seed_interval(np.asarray([_finite(r.get(metric)) for r in rows]))


def paired_interval(rows: Sequence[dict[str, Any]], reference: Sequence[dict[str, Any]], metric: str, index, *,
                    n_boot: int) -> Interval | None:
    """``row - reference`` paired on the common seeds (and their common scenarios)."""
    mine, theirs = {r["seed"]: r for r in rows}, {r["seed"]: r for r in reference}
    seeds = sorted(set(mine) & set(theirs))
    if not seeds:
        return None
    a, b = [mine[s] for s in seeds], [theirs[s] for s in seeds]
    ids = _common_scenarios(a + b, metric, index)
    if len(ids) >= 2:
        interval = ablation_stats.paired_difference(_matrix(a, metric, index, ids), _matrix(b, metric, index, ids),
                                                    n_boot=n_boot)
        if interval is not None:
            return interval
    diffs = np.asarray([_finite(x.get(metric)) - _finite(y.get(metric)) for x, y in zip(a, b, strict=True)])
    return ablation_stats.seed_interval(diffs)


def summarise_grid(spec: AblationSpec, rows: Sequence[dict[str, Any]],
                   scenario_rows: Sequence[Mapping[str, Any]] = ()) -> list[GridPoint]:
    """Every grid point of ``rows`` (first-seen order) with its intervals, differences and verdicts."""
    axes = axis_names(spec)
    index = scenario_index(scenario_rows)
    reference_key = tuple(norm(spec.report.reference[a]) for a in spec.grid)
    groups = group_rows(rows, axes)
    ok_rows = {key: [r for r in group if r["status"] == "ok"] for key, group in groups}
    reference = next((ok_rows[key] for key, _ in groups if tuple(norm(v) for v in key) == reference_key), [])
    n_boot = spec.report.bootstrap
    points = []
    for key, group in groups:
        ok = ok_rows[key]
        point = GridPoint(key=key, rows=list(group), is_reference=tuple(norm(v) for v in key) == reference_key,
                          status=status_text(group))
        for metric in spec.report.metrics:
            source = group if metric in TRAINING_METRICS else ok
            point.cells[metric] = cell_interval(source, metric, index, n_boot=n_boot)
        for metric in spec.report.compare:
            if point.is_reference or not ok or not reference:
                point.differences[metric], point.verdicts[metric] = None, None
                continue
            diff = paired_interval(ok, reference, metric, index, n_boot=n_boot)
            point.differences[metric] = diff
            point.verdicts[metric] = ablation_stats.verdict(diff, metric)
        points.append(point)
    return points
