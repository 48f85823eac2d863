"""An ablation job's figures: ``<job>.png`` (the table's metrics with their 95 % intervals as error bars, the
paper's published figures below, never overlaid) and ``<job>_curves.png`` (each trained model's validation NLL
by step, with where its teacher-forced stage ended).

The error bars are the very intervals of the table (``niva.jobs.ablation_summary``), so figure and table cannot
disagree; a point with a verdict other than "no detectable difference" against the reference is drawn filled, the
others hollow, and the reference row as a diamond.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from niva.atomic import atomic_write_with
from niva.jobs import ablation_stats
from niva.jobs.ablation_format import AXIS_LABELS, METRIC_LABELS, OURS_LABEL, format_axis, published_lookup
from niva.jobs.ablation_spec import AblationSpec
from niva.jobs.ablation_summary import GridPoint, axis_names, norm
from niva.wosac import published as published_module


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    atomic_write_with(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    return path


def _point_at(points: Sequence[GridPoint], axes: Sequence[str], x_axis: str, x: Any, series_axis: str | None,
              s: Any) -> GridPoint | None:
    found = [p for p in points if norm(dict(zip(axes, p.key, strict=True))[x_axis]) == norm(x)
             and (series_axis is None or norm(dict(zip(axes, p.key, strict=True))[series_axis]) == norm(s))]
    return found[0] if len(found) == 1 else None


def render_plot(spec: AblationSpec, rows: Sequence[dict[str, Any]], points: Sequence[GridPoint], path: Path) -> Path:
    """Panels per metric; the top row is ours (mean and 95 % interval), the bottom row the paper's published
    figures, never overlaid."""
    plt = _pyplot()
    axes_names = axis_names(spec)
    x_axis = spec.report.plot_x.split(".", 1)[1]
    series_axis = spec.report.plot_series.split(".", 1)[1] if spec.report.plot_series else None
    metrics = list(spec.report.plot_metrics)
    pub = list(published_lookup(spec).items())
    has_paper = any(any(m in r for m in metrics) for _, r in pub)
    xs = list(dict.fromkeys(r[x_axis] for r in rows)) or [norm(v) for v in spec.grid[spec.report.plot_x]]
    series = list(dict.fromkeys(r[series_axis] for r in rows)) if series_axis else [None]
    nrows = 2 if has_paper else 1
    fig, axes = plt.subplots(nrows, len(metrics), figsize=(4.2 * len(metrics), 3.3 * nrows), squeeze=False)
    for j, metric in enumerate(metrics):
        ax = axes[0][j]
        for s in series:
            at = [_point_at(points, axes_names, x_axis, x, series_axis, s) for x in xs]
            cells = [p.cells.get(metric) if p else None for p in at]
            means = [c.value if c else math.nan for c in cells]
            low = [c.value - c.lo if c and c.has_interval else 0.0 for c in cells]
            high = [c.hi - c.value if c and c.has_interval else 0.0 for c in cells]
            label = f"{AXIS_LABELS.get(series_axis, series_axis)}={s}" if series_axis else OURS_LABEL
            line = ax.errorbar(range(len(xs)), means, yerr=[low, high], marker="o", capsize=3, label=label,
                               markerfacecolor="none")
            color = line.lines[0].get_color()
            for i, p in enumerate(at):
                if p is None or not math.isfinite(means[i]):
                    continue
                if p.is_reference:
                    ax.plot([i], [means[i]], "D", color=color, markersize=6)
                elif p.verdicts.get(metric) in (ablation_stats.BETTER, ablation_stats.WORSE):
                    ax.plot([i], [means[i]], "o", color=color)
            for i, p in enumerate(at):
                if p is None or not p.status:
                    continue
                if math.isfinite(means[i]):  # a training-side figure measured before the failure
                    ax.plot([i], [means[i]], "x", color="tab:red", markersize=10)
                    ax.annotate(p.status, (i, means[i]), textcoords="offset points", xytext=(-4, 6), fontsize=7,
                                ha="right", color="tab:red")
                else:
                    ax.text(i, 0.5, p.status, transform=ax.get_xaxis_transform(), rotation=90, fontsize=8,
                            ha="center", va="center", color="tab:red")
        if not any(p.cells.get(metric) for p in points):
            ax.text(0.5, 0.5, "not measured", transform=ax.transAxes, ha="center", va="center")
        ax.set_title(f"{METRIC_LABELS[metric]}\n[{OURS_LABEL}; 95 % intervals]", fontsize=9)
        _x_ticks(ax, xs, x_axis)
        if series_axis or j == 0:
            ax.legend(fontsize=7)
        if has_paper:
            _paper_panel(axes[1][j], metric, pub, axes_names, xs, x_axis, series, series_axis)
    profiles = sorted({str(r.get("profile")) for r in rows}) or [spec.profile]
    fig.suptitle(f"{spec.title}  (ours: profile {', '.join(profiles)}; filled: differs from the reference, "
                 "diamond: the reference)", fontsize=10)
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)
    return path


def _x_ticks(ax, xs: Sequence[Any], x_axis: str) -> None:
    ax.set_xlim(-0.5, len(xs) - 0.5)
    ax.set_xticks(range(len(xs)), [format_axis(x_axis, x) for x in xs])
    ax.set_xlabel(AXIS_LABELS.get(x_axis, x_axis))
    ax.grid(alpha=0.3)


def _paper_panel(pax, metric: str, pub, axes_names, xs, x_axis, series, series_axis) -> None:
    for s in series:
        pts = []
        for i, x in enumerate(xs):
            for key, r in pub:
                kd = dict(zip(axes_names, key, strict=False))
                if kd.get(x_axis) == norm(x) and (series_axis is None or kd.get(series_axis) == norm(s)):
                    if isinstance(r.get(metric), (int, float)):
                        pts.append((i, r[metric]))
                    elif "status" in r and any(isinstance(q.get(metric), (int, float)) for _, q in pub):
                        pax.text(i, 0.5, r["status"], transform=pax.get_xaxis_transform(), rotation=90,
                                 fontsize=8, ha="center", va="center", color="tab:red")
        if pts:
            label = f"{AXIS_LABELS.get(series_axis, series_axis)}={s}" if series_axis else "paper"
            pax.plot([p[0] for p in pts], [p[1] for p in pts], "s--", color="0.35" if not series_axis else None,
                     label=label)
    pax.set_title(f"{METRIC_LABELS[metric]}\n[{published_module.ABLATION_LABEL}]", fontsize=9)
    _x_ticks(pax, xs, x_axis)
    if not any(isinstance(r.get(metric), (int, float)) for _, r in pub):
        pax.text(0.5, 0.5, "not reported", transform=pax.transAxes, ha="center", va="center")
    elif series_axis and pax.get_legend_handles_labels()[0]:
        pax.legend(fontsize=7)


def render_curves(spec: AblationSpec, curves: Sequence[dict[str, Any]], path: Path) -> Path | None:
    """Validation NLL by step of every model the job's cells used (one line per model: colour per grid point of
    the train axes, line style per seed), a dot where its teacher-forced stage ended; None without curves."""
    if not curves:
        return None
    plt = _pyplot()
    train_axes = [a.split(".", 1)[1] for a in spec.grid if a.startswith("train.")]
    by_model: dict[str, list[dict[str, Any]]] = {}
    for row in curves:
        by_model.setdefault(str(row.get("model_key") or row["cell_key"]), []).append(row)
    settings = list(dict.fromkeys(tuple(rows[0].get(a) for a in train_axes) for rows in by_model.values()))
    seeds = sorted({rows[0]["seed"] for rows in by_model.values()})
    colours = plt.get_cmap("viridis")
    styles = ["-", "--", ":", "-."]
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    for rows in by_model.values():
        rows = sorted(rows, key=lambda r: r["step"])
        first = rows[0]
        setting = tuple(first.get(a) for a in train_axes)
        colour = colours(settings.index(setting) / max(1, len(settings) - 1)) if len(settings) > 1 else "tab:blue"
        label = ", ".join(f"{AXIS_LABELS.get(a, a)} {format_axis(a, v)}"
                          for a, v in zip(train_axes, setting, strict=True))
        label = f"{label + ', ' if label else ''}seed {first['seed']}"
        steps = [r["step"] for r in rows]
        values = [r.get("val_nll") for r in rows]
        ax.plot(steps, values, styles[seeds.index(first["seed"]) % len(styles)], color=colour, marker=".",
                label=label)
        end = first.get("pretrain_steps")
        at_end = [v for st, v in zip(steps, values, strict=True) if st == end]
        if at_end:
            ax.plot([end], at_end, "o", color=colour, markersize=7)
    ax.set_xlabel("training step")
    ax.set_ylabel("validation NLL (nats / agent-step)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    rule = spec.train.plateau_rule()
    ax.set_title(f"{spec.title}: validation curves (dot: end of the teacher-forced stage)"
                 f"{chr(10) + 'stop rule: ' + rule.describe() if rule else ''}", fontsize=8)
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)
    return path
