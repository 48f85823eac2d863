"""Leaderboard tables (Markdown, LaTeX, CSV) from scoring runs, with the paper's published rows kept apart.

Our rows come only from ``metrics.json`` files written by ``niva evaluate`` / ``niva eval-val`` (values with their
95 % bootstrap CIs, the data set, config and scenario count beside them, because a number on synthetic data is not a
WOMD test number). The published rows come only from :mod:`niva.wosac.published` and are printed under their own
heading, never interleaved with ours.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from niva.atomic import atomic_write_text
from niva.tex import tex_escape
from niva.wosac import published

PUBLISHED_HEADING = "Published WOMD test-split figures (Lu et al.), not our results"
OURS_HEADING = "Our runs"
# (column label, metrics.json bucket name) in table order.
METRIC_COLUMNS: tuple[tuple[str, str], ...] = (
    ("realism", "realism_meta_metric"),
    ("kinematic", "kinematic_metrics"),
    ("interactive", "interactive_metrics"),
    ("map-based", "map_based_metrics"),
    ("minADE", "min_ade"),
)


def find_runs(paths: Iterable[str | os.PathLike]) -> list[Path]:
    """Each path is a run folder (holding metrics.json), a metrics.json itself, or a folder of run folders."""
    found: list[Path] = []
    for p in map(Path, paths):
        if p.is_file() and p.name == "metrics.json":
            found.append(p)
        elif (p / "metrics.json").is_file():
            found.append(p / "metrics.json")
        elif p.is_dir():
            found.extend(sorted(p.glob("*/metrics.json")))
        else:
            raise FileNotFoundError(f"{p}: neither a run folder with metrics.json nor a folder of runs")
    return found


def load_run(path: Path) -> dict[str, Any]:
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: unreadable metrics.json ({exc})") from exc
    missing = [name for _, name in METRIC_COLUMNS if name not in doc]
    if missing:
        raise ValueError(f"{path}: not a scoring report (missing {missing})")
    doc["_path"] = str(path)
    return doc


def _num(v: Any, digits: int = 4) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return f"{v:.{digits}f}"


def _params(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, str):
        return v
    if v >= 1e6:
        return f"{v / 1e6:.1f}M"
    if v >= 1e3:
        return f"{v / 1e3:.1f}k"
    return str(int(v))


def our_rows(runs: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """One row per run, best realism first."""
    rows = []
    for doc in runs:
        model = str(doc.get("policy", "?"))
        if doc.get("closed_loop_compliant") is False:
            model += " (oracle: reads the logged future)"
        row: dict[str, Any] = {"source": "ours", "model": model}
        for label, name in METRIC_COLUMNS:
            row[label] = doc[name]["value"]
            row[label + "_ci95"] = doc[name].get("ci95")
        row["#params"] = doc.get("num_parameters")
        row["ms/scenario"] = (doc.get("ms_per_scenario") or {}).get("rollout")
        row["data"] = doc.get("data")
        row["config"] = doc.get("config")
        row["n"] = doc.get("n_scenarios")
        row["engine"] = doc.get("engine")
        row["complete"] = doc.get("complete", True)
        rows.append(row)
    rows.sort(key=lambda r: -(r["realism"] if isinstance(r["realism"], float) and not math.isnan(r["realism"]) else -1))
    return rows


def published_rows() -> list[dict[str, Any]]:
    rows = []
    for ref in published.TEST_LEADERBOARD:
        row: dict[str, Any] = {"source": "published (Lu et al., WOMD test)", "model": ref["model"]}
        for label, name in METRIC_COLUMNS:
            row[label] = ref.get(name)
        row["#params"] = ref.get("num_parameters")
        row["ms/scenario"] = ref.get("ms_per_scenario")
        rows.append(row)
    return rows


def _with_ci(row: Mapping[str, Any], label: str) -> str:
    ci = row.get(label + "_ci95")
    value = _num(row[label])
    return f"{value} [{_num(ci[0])}, {_num(ci[1])}]" if ci and value != "-" else value


def _data_label(data: Any) -> str:
    return ", ".join(map(str, data)) if isinstance(data, list) else str(data)


def render_markdown(ours: Sequence[Mapping[str, Any]], refs: Sequence[Mapping[str, Any]]) -> str:
    labels = [label for label, _ in METRIC_COLUMNS]
    out = [f"## {OURS_HEADING}", ""]
    if ours:
        out.append("Values with 95 % bootstrap confidence intervals over scenarios.")
        out.append("")
        out.append("| model | " + " | ".join(labels) + " | #params | ms/scenario | data | config | n |")
        out.append("|---" * (len(labels) + 6) + "|")
        for r in ours:
            cells = [r["model"] + ("" if r.get("complete", True) else " (incomplete)")]
            cells += [_with_ci(r, label) for label in labels]
            cells += [_params(r["#params"]), _num(r["ms/scenario"], 1), f"`{_data_label(r['data'])}`",
                      str(r["config"]), str(r["n"])]
            out.append("| " + " | ".join(cells) + " |")
    else:
        out.append("(no runs found)")
    out += ["", f"## {PUBLISHED_HEADING}", "",
            f"Source: {published.SOURCE}. WOSAC 2024 metric, 32 rollouts, real WOMD test split - "
            "not comparable with runs on other data.", "",
            "| model | " + " | ".join(labels) + " | #params | ms/scenario |",
            "|---" * (len(labels) + 3) + "|"]
    for r in refs:
        cells = [r["model"]] + [_num(r[label]) for label in labels] + [_params(r["#params"]), _num(r["ms/scenario"], 1)]
        out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out) + "\n"


def render_latex(ours: Sequence[Mapping[str, Any]], refs: Sequence[Mapping[str, Any]]) -> str:
    labels = [label for label, _ in METRIC_COLUMNS]
    ncol = 1 + len(labels) + 2
    lines = [
        r"\begin{tabular}{l" + "r" * (ncol - 1) + "}",
        r"\toprule",
        "model & " + " & ".join(labels) + r" & \#params & ms/scenario \\",
        r"\midrule",
        rf"\multicolumn{{{ncol}}}{{l}}{{\emph{{{OURS_HEADING} (95\,\% bootstrap CI in the .md/.csv)}}}} \\",
    ]
    for r in ours:
        cells = [tex_escape(str(r["model"]))] + [_num(r[label]) for label in labels]
        cells += [tex_escape(_params(r["#params"])), _num(r["ms/scenario"], 1)]
        lines.append(" & ".join(cells) + r" \\")
    lines += [r"\midrule", rf"\multicolumn{{{ncol}}}{{l}}{{\emph{{{tex_escape(PUBLISHED_HEADING)}}}}} \\"]
    for r in refs:
        cells = [tex_escape(str(r["model"]))] + [_num(r[label]) for label in labels]
        cells += [tex_escape(_params(r["#params"])), _num(r["ms/scenario"], 1)]
        lines.append(" & ".join(cells) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}"]
    return "\n".join(lines) + "\n"


def render_csv(ours: Sequence[Mapping[str, Any]], refs: Sequence[Mapping[str, Any]]) -> str:
    labels = [label for label, _ in METRIC_COLUMNS]
    header = ["source", "model"]
    for label in labels:
        header += [label, label + "_ci95_lo", label + "_ci95_hi"]
    header += ["#params", "ms/scenario", "data", "config", "n", "engine"]
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(header)
    for r in [*ours, *refs]:
        row = [r["source"], r["model"]]
        for label in labels:
            ci = r.get(label + "_ci95") or [None, None]
            row += [r.get(label), ci[0], ci[1]]
        row += [r.get("#params"), r.get("ms/scenario"), _data_label(r["data"]) if r.get("data") is not None else None,
                r.get("config"), r.get("n"), r.get("engine")]
        w.writerow(["" if v is None else v for v in row])
    return buf.getvalue()


def write_leaderboard(run_paths: Iterable[str | os.PathLike], out_prefix: str | os.PathLike) -> dict[str, Path]:
    """Write ``<out_prefix>.md/.tex/.csv``; returns the paths."""
    runs = [load_run(p) for p in find_runs(run_paths)]
    ours, refs = our_rows(runs), published_rows()
    prefix = Path(out_prefix)
    paths = {}
    for ext, text in (("md", "# Leaderboard\n\n" + render_markdown(ours, refs)),
                      ("tex", render_latex(ours, refs)), ("csv", render_csv(ours, refs))):
        paths[ext] = atomic_write_text(prefix.with_name(prefix.name + "." + ext), text)
    return paths
