"""An ablation job's outputs: ``results.csv``, ``scenarios.csv``, ``curves.csv``, ``table.md`` / ``.tex`` / ``.csv``,
``<job>.png`` (and ``<job>_curves.png``), ``provenance.json``.

Tables are laid out like the paper's (one row per ablated setting) with our measured figures in one group of
columns and the paper's published WOMD figures (``niva.wosac.published``) in a separate, labelled group: the two
are never mixed in one cell, because ours come from other data and budgets. Each of our cells is ``mean [95 %
interval]``, and each compared metric gets two more columns: the paired difference to the reference row with its
interval, and the verdict ("better" / "worse" / "no detectable difference at this budget"); the numbers come from
``niva.jobs.ablation_summary`` (statistics: ``niva.jobs.ablation_stats``), the plots from ``niva.jobs.ablation_plot``.
Everything renders from ``results.csv`` + ``scenarios.csv`` (+ ``curves.csv``) alone, so a table can be rebuilt (or
checked) without rerunning anything.
"""

from __future__ import annotations

import csv
import io
import json
import os
import platform
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from niva.atomic import atomic_write_text
from niva.git_state import git_state
from niva.jobs import ablation_plot, ablation_stats
from niva.jobs.ablation_format import (
    AXIS_LABELS,
    AXIS_LABELS_TEX,
    METRIC_LABELS,
    OURS_LABEL,
    REFERENCE_TEXT,
    TEX_DELTA,
    format_axis,
    format_interval,
    format_value,
    published_lookup,
    published_metrics,
    reference_label,
)
from niva.jobs.ablation_models import curve_rows
from niva.jobs.ablation_spec import KNOWN_METRICS, AblationSpec
from niva.jobs.ablation_summary import GridPoint, axis_names, norm, summarise_grid
from niva.tex import tex_escape
from niva.wosac import published as published_module

# results.csv: fixed leading columns, then one column per axis, then every metric.
LEAD_COLUMNS = ("job", "profile", "cell_key", "seed", "status", "model_key")
TAIL_COLUMNS = ("num_val_scenarios", "rollouts", "engine", "metric_config", "memory_measure", "eval_wall_s",
                "cell_wall_s")


# ------------------------------------------------------------------------------------------------ results.csv
def results_rows(cells: Sequence[dict[str, Any]], spec: AblationSpec) -> list[dict[str, Any]]:
    """One flat row per cell record (and seed): axes by their short names, all metrics."""
    rows = []
    for rec in cells:
        metrics = rec.get("metrics", {})
        row: dict[str, Any] = {
            "job": rec["job"], "profile": rec["profile"], "cell_key": rec["cell_key"], "seed": rec["seed"],
            "status": rec["status"], "model_key": rec.get("model_key", ""),
        }
        for axis in spec.grid:
            row[axis.split(".", 1)[1]] = rec["params"][axis]
        for m in KNOWN_METRICS:
            row[m] = metrics.get(m)
        row.update(
            num_val_scenarios=metrics.get("num_val_scenarios"), rollouts=metrics.get("rollouts"),
            engine=metrics.get("engine"), metric_config=metrics.get("metric_config"),
            memory_measure=rec.get("train", {}).get("memory_measure"), eval_wall_s=rec.get("eval_wall_s"),
            cell_wall_s=rec.get("wall_s", {}).get("total"),
        )
        rows.append(row)
    return rows


def csv_columns(spec: AblationSpec) -> list[str]:
    return [*LEAD_COLUMNS, *(a.split(".", 1)[1] for a in spec.grid), *KNOWN_METRICS, *TAIL_COLUMNS]


def write_results_csv(rows: Sequence[dict[str, Any]], columns: Sequence[str], path: Path) -> None:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(columns), extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: "" if row.get(k) is None else row.get(k) for k in columns})
    atomic_write_text(path, buf.getvalue())


def _parse(value: str) -> Any:
    if value == "":
        return None
    for cast in (int, float):
        try:
            return cast(value)
        except ValueError:
            pass
    return value


def read_results_csv(path: str | os.PathLike) -> list[dict[str, Any]]:
    """Any of the job's CSV files (results, scenarios, curves, table) as rows of numbers and strings."""
    with open(path, newline="") as fh:
        return [{k: _parse(v) for k, v in row.items()} for row in csv.DictReader(fh)]


SCENARIO_LEAD = ("job", "cell_key", "seed", "scenario_id")


def scenario_rows(cells: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per cell and validation scenario: the per-scenario metrics the intervals resample."""
    rows = []
    for rec in cells:
        for sid, values in sorted((rec.get("per_scenario") or {}).items()):
            rows.append({"job": rec["job"], "cell_key": rec["cell_key"], "seed": rec["seed"], "scenario_id": sid,
                         **values})
    return rows


def scenario_columns(rows: Sequence[dict[str, Any]]) -> list[str]:
    metrics = sorted({k for r in rows for k in r} - set(SCENARIO_LEAD), key=lambda m: (m not in KNOWN_METRICS,
                     KNOWN_METRICS.index(m) if m in KNOWN_METRICS else 0, m))
    return [*SCENARIO_LEAD, *metrics]


# ------------------------------------------------------------------------------------------------ tables
def _published_cell(row: dict[str, Any] | None, metric: str) -> str:
    if row is None:
        return "-"
    if metric in row:
        value = row[metric]
        return format_value(metric, value) if isinstance(value, (int, float)) else str(value)
    return str(row.get("status", "-"))


def table_points(spec: AblationSpec, rows: Sequence[dict[str, Any]],
                 scenarios: Sequence[dict[str, Any]] = ()) -> list[GridPoint]:
    """The grid points with their statistics, in the paper's row order (e.g. N_agent outer, N_map inner) when it
    has a published table; settings it lacks come last, in grid order."""
    points = summarise_grid(spec, rows, scenarios)
    pub = published_lookup(spec)
    if pub:
        order = {k: i for i, k in enumerate(pub)}
        points.sort(key=lambda p: order.get(tuple(norm(v) for v in p.key), len(order)))
    return points


def _ours_cell(point: GridPoint, metric: str) -> str:
    text = format_interval(metric, point.cells.get(metric))
    if metric == "num_parameters" or not point.status:
        return text
    return f"{text} ({point.status})" if text != "-" else point.status  # e.g. memory measured up to the failure


def _comparison_cells(point: GridPoint, metric: str) -> list[str]:
    """[difference to the reference with its interval, verdict] of one compared metric."""
    if point.is_reference:
        return [REFERENCE_TEXT, REFERENCE_TEXT]
    if point.status:
        return [point.status, "-"]
    return [format_interval(metric, point.differences.get(metric), signed=True), point.verdicts.get(metric) or "-"]


def table_model(spec: AblationSpec, rows: Sequence[dict[str, Any]],
                scenarios: Sequence[dict[str, Any]] = ()) -> dict[str, Any]:
    """The table as data (header, body strings, groups): the one layout that the .md and .tex renderers share."""
    pub = published_lookup(spec)
    pub_metrics = published_metrics(spec)
    body = []
    for point in table_points(spec, rows, scenarios):
        pub_row = pub.get(tuple(norm(v) for v in point.key))
        body.append({
            "axes": [format_axis(a, v) for a, v in zip(axis_names(spec), point.key, strict=True)],
            "ours": [_ours_cell(point, m) for m in spec.report.metrics],
            "compare": [c for m in spec.report.compare for c in _comparison_cells(point, m)],
            "paper": [_published_cell(pub_row, m) for m in pub_metrics],
        })
    return {"axes": axis_names(spec), "ours_metrics": list(spec.report.metrics),
            "compare_metrics": list(spec.report.compare), "paper_metrics": pub_metrics, "body": body}


def describe_ours(spec: AblationSpec, rows: Sequence[dict[str, Any]], scenarios: Sequence[dict[str, Any]] = ()) -> str:
    """What our numbers were measured on (so nobody reads them as WOMD figures) and how to read the intervals."""
    first = next((r for r in rows if r.get("status") == "ok"), rows[0] if rows else {})
    data = "synthetic WOMD-format data" if spec.data.source == "synth" else f"WOMD ({spec.data.womd_dir})"
    seeds = sorted({r["seed"] for r in rows})
    memory = {r.get("memory_measure") for r in rows if r.get("memory_measure")}
    parts = [
        f"{OURS_LABEL}: measured by `niva ablation` on {data}, split `{spec.data.val_split}`",
        f"{first.get('num_val_scenarios', '?')} scenarios x {first.get('rollouts', spec.eval.rollouts)} rollouts",
        f"metric config {first.get('metric_config', spec.eval.metric_config)}, "
        f"engine {first.get('engine', spec.eval.engine)}",
        "profile " + ", ".join(f"`{p}`" for p in sorted({str(r.get("profile")) for r in rows} or {spec.profile})),
        f"seeds {seeds}",
    ]
    if memory and "peak_train_memory_mb" in spec.report.metrics:
        parts.append("peak memory measured as " + "; ".join(sorted(memory)))
    how = ("95 % intervals: " + ("two-stage bootstrap over scenarios and seeds" if scenarios else
                                 "t-interval over seeds (no per-scenario values)")
           + f" ({spec.report.bootstrap} replicates); figures measured once per cell (CPU ms, memory, training "
             "time): t-interval over seeds, none with one seed; parameter counts exact")
    parts.append(how)
    if spec.report.compare:
        directions = ", ".join(f"{METRIC_LABELS[m]} {'higher' if ablation_stats.DIRECTION[m] > 0 else 'lower'}"
                               for m in spec.report.compare)
        parts.append(f"Δ: paired difference to the reference row ({reference_label(spec)}) on the same scenarios "
                     f"and seeds, with its 95 % interval; verdict {ablation_stats.BETTER!r} / "
                     f"{ablation_stats.WORSE!r} when the interval excludes 0 (better = {directions}), else "
                     f"{ablation_stats.NO_DIFFERENCE!r}")
    return "; ".join(parts) + "."


def _compare_headers(spec: AblationSpec, *, tex: bool) -> list[str]:
    out = []
    delta = TEX_DELTA if tex else "Δ"
    for m in spec.report.compare:
        label = tex_escape(METRIC_LABELS[m]) if tex else METRIC_LABELS[m]
        out += [f"{delta} {label} vs ref", f"{label} verdict"]
    return out


def render_markdown(spec: AblationSpec, rows: Sequence[dict[str, Any]],
                    scenarios: Sequence[dict[str, Any]] = ()) -> str:
    model = table_model(spec, rows, scenarios)
    header = [AXIS_LABELS.get(a, a) for a in model["axes"]]
    header += [f"{METRIC_LABELS[m]} [{OURS_LABEL}]" for m in model["ours_metrics"]]
    header += [f"{h} [{OURS_LABEL}]" for h in _compare_headers(spec, tex=False)]
    header += [f"{METRIC_LABELS[m]} [{published_module.ABLATION_LABEL}]" for m in model["paper_metrics"]]
    lines = [f"# {spec.title}", ""]
    if spec.report.caption:
        lines += [spec.report.caption, ""]
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for row in model["body"]:
        lines.append("| " + " | ".join(row["axes"] + row["ours"] + row["compare"] + row["paper"]) + " |")
    lines += ["", describe_ours(spec, rows, scenarios)]
    if model["paper_metrics"]:
        lines.append(
            f"{published_module.ABLATION_LABEL}: the paper's figures as printed (WOMD validation split, 32 rollouts, "
            "WOSAC 2024), from `niva/wosac/published.py`; reference only, not comparable with ours "
            "(other data, budget and hardware)."
        )
    return "\n".join(lines) + "\n"


def render_latex(spec: AblationSpec, rows: Sequence[dict[str, Any]], scenarios: Sequence[dict[str, Any]] = ()) -> str:
    """A booktabs table with two column groups: ours (with the comparison columns) | paper (WOMD val, published)."""
    model = table_model(spec, rows, scenarios)
    n_axes, n_paper = len(model["axes"]), len(model["paper_metrics"])
    n_ours = len(model["ours_metrics"]) + 2 * len(model["compare_metrics"])
    cols = "l" * n_axes + "|" + "r" * n_ours + ("|" + "r" * n_paper if n_paper else "")
    group = [f"\\multicolumn{{{n_axes}}}{{c}}{{}}", f"\\multicolumn{{{n_ours}}}{{c}}{{{OURS_LABEL}}}"]
    if n_paper:
        group.append(f"\\multicolumn{{{n_paper}}}{{c}}{{{tex_escape(published_module.ABLATION_LABEL)}}}")
    header = [AXIS_LABELS_TEX.get(a, tex_escape(a)) for a in model["axes"]]
    header += [tex_escape(METRIC_LABELS[m]) for m in model["ours_metrics"]]
    header += _compare_headers(spec, tex=True)
    header += [tex_escape(METRIC_LABELS[m]) for m in model["paper_metrics"]]
    out = [
        "% Generated by `niva ablation` from results.csv and scenarios.csv; do not edit by hand.",
        "\\begin{table}[t]", "\\centering", f"\\begin{{tabular}}{{{cols}}}", "\\toprule",
        " & ".join(group) + " \\\\",
        " & ".join(header) + " \\\\", "\\midrule",
    ]
    for row in model["body"]:
        out.append(" & ".join(tex_escape(c) for c in row["axes"] + row["ours"] + row["compare"] + row["paper"])
                   + " \\\\")
    caption = tex_escape(describe_ours(spec, rows, scenarios)).replace("Δ", TEX_DELTA)
    out += ["\\bottomrule", "\\end{tabular}",
            f"\\caption{{{tex_escape(spec.title)}. {caption}}}",
            f"\\label{{tab:ablation-{spec.name}}}", "\\end{table}"]
    return "\n".join(out) + "\n"


def table_csv_rows(spec: AblationSpec, points: Sequence[GridPoint]) -> list[dict[str, Any]]:
    """``table.csv``: the table's numbers unformatted, one row per grid point."""
    out = []
    for p in points:
        row: dict[str, Any] = dict(zip(axis_names(spec), p.key, strict=True))
        row.update(reference=p.is_reference, status=p.status or "ok", n_seeds=len({r["seed"] for r in p.rows}))
        for m in spec.report.metrics:
            iv = p.cells.get(m)
            row.update({m: iv.value if iv else None, f"{m}_lo": iv.lo if iv else None,
                        f"{m}_hi": iv.hi if iv else None, f"{m}_interval": iv.method if iv else None,
                        f"{m}_n_scenarios": iv.n_scenarios if iv else None})
        for m in spec.report.compare:
            d = p.differences.get(m)
            row.update({f"delta_{m}": d.value if d else None, f"delta_{m}_lo": d.lo if d else None,
                        f"delta_{m}_hi": d.hi if d else None,
                        f"verdict_{m}": REFERENCE_TEXT if p.is_reference else p.verdicts.get(m)})
        out.append(row)
    return out


# ------------------------------------------------------------------------------------------------ provenance
def package_versions() -> dict[str, str | None]:
    """Versions from installed metadata (no import of TensorFlow just to ask)."""
    from importlib import metadata

    out: dict[str, str | None] = {"python": sys.version.split()[0]}
    for name in ("niva-sim", "torch", "numpy", "tensorflow-cpu", "waymo-open-dataset-tf-2-12-0", "protobuf",
                 "pandas", "matplotlib", "PyYAML"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def machine_info() -> dict[str, Any]:
    info: dict[str, Any] = {"node": platform.node(), "platform": platform.platform(), "cpu_count": os.cpu_count()}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                info["cpu_model"] = line.split(":", 1)[1].strip()
                break
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                info["mem_total_gb"] = round(int(line.split()[1]) / 2**20, 1)
                break
    except OSError:
        pass
    if "torch" in sys.modules:
        torch = sys.modules["torch"]
        if torch.cuda.is_available():
            info["gpus"] = [torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count())]
    return info


def provenance(result: Any) -> dict[str, Any]:
    spec: AblationSpec = result.spec
    return {
        "job": spec.name,
        "profile": spec.profile,
        "spec_path": spec.source,
        "spec_hash": spec.spec_hash(),
        "spec_resolved": spec.to_json_dict(),
        "git": git_state().as_dict(),
        "data_manifest": result.data.manifest if result.data is not None else None,
        "packages": package_versions(),
        "machine": machine_info(),
        "job_wall_s_this_run": result.wall_s,
        "cells_computed_this_run": result.computed,
        "cells_reused": result.reused,
        "cells": [
            {"cell_key": c["cell_key"], "status": c["status"], "model_key": c.get("model_key"),
             "model_reused": c.get("model_reused"), "wall_s": c.get("wall_s"), "finished_at": c.get("finished_at"),
             "train_wall_s": c.get("train", {}).get("train_wall_s"), "memory_measure": c.get("train", {}).get(
                 "memory_measure"), "checkpoint": c.get("train", {}).get("checkpoint"),
             "model_source": (c.get("train", {}).get("info") or {}).get("source", "trained"),
             "stop": (c.get("train", {}).get("info") or {}).get("stop"),
             "evaluation_shared_from": (c.get("evaluation") or {}).get("shared_from")}
            for c in result.cells
        ],
        "published_source": published_module.SOURCE if spec.report.published else None,
    }


def write_reports(result: Any) -> dict[str, Path]:
    """Every output of a job, each written atomically; the tables and plots are rendered from the CSV files just
    written, exactly as a later rebuild would."""
    spec: AblationSpec = result.spec
    out: Path = result.out_dir
    paths = {
        "results": out / "results.csv",
        "scenarios": out / "scenarios.csv",
        "curves": out / "curves.csv",
        "table_md": out / "table.md",
        "table_tex": out / "table.tex",
        "table_csv": out / "table.csv",
        "plot": out / f"{spec.name}.png",
        "curves_plot": out / f"{spec.name}_curves.png",
        "provenance": out / "provenance.json",
    }
    write_results_csv(results_rows(result.cells, spec), csv_columns(spec), paths["results"])
    scenarios = scenario_rows(result.cells)
    write_results_csv(scenarios, scenario_columns(scenarios), paths["scenarios"])
    curves = curve_rows(result.cells)
    write_results_csv(curves, list(dict.fromkeys(k for r in curves for k in r)) or ["cell_key"], paths["curves"])
    rows, scenarios, curves = (read_results_csv(paths[k]) for k in ("results", "scenarios", "curves"))
    points = table_points(spec, rows, scenarios)
    atomic_write_text(paths["table_md"], render_markdown(spec, rows, scenarios))
    atomic_write_text(paths["table_tex"], render_latex(spec, rows, scenarios))
    table = table_csv_rows(spec, points)
    write_results_csv(table, list(dict.fromkeys(k for r in table for k in r)), paths["table_csv"])
    ablation_plot.render_plot(spec, rows, points, paths["plot"])
    if ablation_plot.render_curves(spec, curves, paths["curves_plot"]) is None:
        paths.pop("curves_plot")  # no model of this job validated during training
    atomic_write_text(paths["provenance"], json.dumps(provenance(result), indent=2, default=str))
    return paths
