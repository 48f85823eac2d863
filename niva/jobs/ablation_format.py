"""How an ablation table names and prints things: metric and axis labels, number formats, intervals, and the
paper's published rows keyed like our grid points.

Why a module of its own: the tables (``niva.jobs.ablation_report``) and the plots (``niva.jobs.ablation_plot``)
print the same labels and look up the same published rows; both import them from here.
"""

from __future__ import annotations

from typing import Any

from niva.jobs.ablation_spec import AblationSpec
from niva.jobs.ablation_stats import Interval
from niva.jobs.ablation_summary import axis_names, norm
from niva.wosac import published as published_module

# Display names, as the paper's tables print them.
METRIC_LABELS: dict[str, str] = {
    "realism_meta_metric": "realism",
    "kinematic_metrics": "kinematic",
    "interactive_metrics": "interactive",
    "map_based_metrics": "map-based",
    "min_ade": "minADE",
    "simulated_collision_rate": "collision rate",
    "simulated_offroad_rate": "offroad rate",
    "simulated_traffic_light_violation_rate": "red-light rate",
    "ms_per_scenario": "ms / scenario",
    "cpu_ms_per_scenario": "CPU ms / scenario",
    "num_parameters": "params",
    "peak_train_memory_mb": "peak train memory / batch (MB)",
    "probe_peak_rss_mb": "peak RSS rise / batch, CPU (MB)",
    "probe_peak_gpu_mb": "peak GPU memory / batch (MB)",
    "train_wall_s": "train time (s)",
}
AXIS_LABELS: dict[str, str] = {"n_map": "N_map", "n_agent": "N_agent", "data_ratio": "data ratio",
                               "n_blocks": "blocks"}
AXIS_LABELS_TEX: dict[str, str] = {"n_map": "$N_\\mathrm{map}$", "n_agent": "$N_\\mathrm{agent}$",
                                   "data_ratio": "data ratio", "n_blocks": "blocks"}
DECIMALS: dict[str, int] = {"min_ade": 4, "ms_per_scenario": 1, "cpu_ms_per_scenario": 1, "peak_train_memory_mb": 1,
                            "probe_peak_rss_mb": 1, "probe_peak_gpu_mb": 1, "train_wall_s": 1}
OURS_LABEL = "ours"
REFERENCE_TEXT = "reference"
TEX_DELTA = "$\\Delta$"


def format_value(metric: str, value: float, *, signed: bool = False) -> str:
    if metric == "num_parameters":
        return f"{value:{'+' if signed else ''},.0f}"
    return f"{value:{'+' if signed else ''}.{DECIMALS.get(metric, 4)}f}"


def format_interval(metric: str, interval: Interval | None, *, signed: bool = False) -> str:
    """``0.7419 [0.7220, 0.7617]``; a figure without an interval (one seed, exact) as the bare value; ``-``."""
    if interval is None:
        return "-"
    text = format_value(metric, interval.value, signed=signed)
    if not interval.has_interval:
        return text
    return f"{text} [{format_value(metric, interval.lo)}, {format_value(metric, interval.hi)}]"


def format_axis(axis: str, value: Any) -> str:
    if axis == "data_ratio":
        return f"{float(value) * 100:g} %"
    return str(value)


def reference_label(spec: AblationSpec) -> str:
    """``N_map 16, N_agent 4`` / ``blocks 1`` / ``data ratio 100 %``."""
    return ", ".join(f"{AXIS_LABELS.get(a, a)} {format_axis(a, spec.report.reference[axis])}"
                     for a, axis in zip(axis_names(spec), spec.grid, strict=True))


def published_lookup(spec: AblationSpec) -> dict[tuple[Any, ...], dict[str, Any]]:
    """Published rows keyed like our grid points (axis short names, via ``report.published_keys``)."""
    if not spec.report.published:
        return {}
    out = {}
    for row in published_module.ablation_rows(spec.report.published):
        key = []
        for axis in spec.grid:
            name = spec.report.published_keys.get(axis, axis.split(".", 1)[1])
            if name not in row:
                break
            key.append(norm(row[name]))
        else:
            out[tuple(key)] = row
    return out


def published_metrics(spec: AblationSpec) -> list[str]:
    """Our table metrics that the paper's table reports (its columns in our table)."""
    rows = published_lookup(spec).values()
    return [m for m in spec.report.metrics if any(m in r for r in rows)]
