"""The controllability study's figures, drawn from its folder alone (``control.json`` + ``cache/``):

- ``nmi_heatmap.png``: the contingency tables of learned intention k (rows) against the true intention
  (columns) for NIVA's E-step and for the k-means baseline, coloured by the row-normalised share, with counts;
- ``style_sweep.png``: free-flow speed and time headway against the style value ``s`` per agent (thin) and on
  average (thick), vehicles and cyclists apart; and the validation agents' ``s`` against their true style;
- ``forced_examples.png``: for a few agents, the map, the history (black), the logged future (dashed) and the
  rollouts under each forced intention k (one colour per k, legend: the mapped manoeuvre and how many of the
  rollouts the classifier credits).

``niva plot --control --study DIR`` redraws them; ``niva control-study`` draws them at the end.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def _load(path: Path):
    if not path.is_file():
        return None
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def plot_study(study: str | Path, out: str | Path | None = None) -> dict[str, Path]:
    """Draw every figure the study folder has data for; returns {name: path}."""
    import matplotlib

    matplotlib.use("Agg")
    study = Path(study)
    doc_path = study / "control.json"
    if not doc_path.is_file():
        raise FileNotFoundError(f"{doc_path}: no control-study results (run `niva control-study --out {study}`)")
    doc = json.loads(doc_path.read_text())
    out = Path(out) if out is not None else study
    paths: dict[str, Path] = {}
    if doc.get("intention_nmi"):
        paths["nmi_heatmap"] = _heatmap(doc, out / "nmi_heatmap.png")
    curves = _load(study / "cache" / "sweep_curves.npz")
    if curves is not None and doc.get("style_monotonic_fraction"):
        paths["style_sweep"] = _sweep(doc, curves, out / "style_sweep.png")
    ex = _load(study / "cache" / "examples.npz")
    if ex is not None and int(ex["count"]) > 0 and doc.get("forced_intention_success"):
        paths["forced_examples"] = _examples(doc, study / "cache", ex, out / "forced_examples.png")
    return paths


def _save(fig, path: Path) -> Path:
    import matplotlib.pyplot as plt

    from niva.atomic import atomic_write_with

    fig.tight_layout()
    atomic_write_with(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    plt.close(fig)
    return path


def _fmt(e) -> str:
    if not e or e.get("value") is None:
        return "n/a"
    ci = e.get("ci95")
    return f"{e['value']:.3f}" + (f" [{ci[0]:.3f}, {ci[1]:.3f}]" if ci else "") + f", n={e.get('n')}"


def _heatmap(doc: dict, path: Path) -> Path:
    import matplotlib.pyplot as plt

    panels = [("NIVA E-step argmax q(z)", doc["intention_nmi"]),
              ("baseline: k-means of logged end points", doc.get("baseline_intention_nmi_kmeans"))]
    panels = [(t, e) for t, e in panels if e and e.get("contingency")]
    fig, axes = plt.subplots(1, len(panels), figsize=(6.2 * len(panels), 4.2), squeeze=False)
    mapping = doc.get("fit", {}).get("mapping") or []
    for ax, (title, e) in zip(axes[0], panels):
        c = e["contingency"]
        counts = np.asarray(c["counts"], np.float64)
        share = counts / np.maximum(counts.sum(1, keepdims=True), 1)
        ax.imshow(share, cmap="viridis", vmin=0, vmax=1, aspect="auto")
        for i in range(counts.shape[0]):
            for j in range(counts.shape[1]):
                if counts[i, j]:
                    ax.text(j, i, f"{int(counts[i, j])}", ha="center", va="center", fontsize=7,
                            color="white" if share[i, j] < 0.6 else "black")
        rows = list(c["rows"])
        if title.startswith("NIVA") and mapping:
            rows = [f"{r} -> {m or '-'}" for r, m in zip(rows, mapping)]
        ax.set_yticks(range(len(rows)), rows, fontsize=7)
        ax.set_xticks(range(len(c["columns"])), [s.replace("_", "\n") for s in c["columns"]], fontsize=7)
        ax.set_xlabel("true intention")
        ax.set_title(f"{title}\nNMI {_fmt(e)}", fontsize=8)
    fig.suptitle("learned intention vs true intention (validation, vehicles + cyclists; colour: row share)",
                 fontsize=9)
    return _save(fig, path)


def _sweep(doc: dict, curves: dict, path: Path) -> Path:
    import matplotlib.pyplot as plt

    s = curves["styles"]
    types = curves["agent_type"]
    summary = doc["style_monotonic_fraction"]
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.0))
    for ax, key, label in ((axes[0], "free_speed", "free-flow speed (m/s, p90 of free steps)"),
                           (axes[1], "headway", "time headway (s, median while following)")):
        for t, colour, name in ((1, "tab:blue", "vehicles"), (3, "tab:orange", "cyclists")):
            v = curves[key][types == t]
            v = v[np.isfinite(v).all(1)]
            for line in v[:150]:
                ax.plot(s, line, color=colour, lw=0.4, alpha=0.25)
            if len(v):
                ax.plot(s, v.mean(0), color=colour, lw=2.2, label=f"{name} (mean of {len(v)})")
        ax.set_xlabel("style s along w (prior std)")
        ax.set_ylabel(label)
        ax.legend(fontsize=7)
    axes[0].set_title(f"monotone (speed up, headway down): {_fmt(summary)}\n"
                      f"speed per unit s: {_fmt(summary.get('speed_per_unit_s'))}", fontsize=8)
    axes[1].set_title(f"headway monotone: {_fmt(summary.get('headway_monotonic_fraction'))}", fontsize=8)
    st = doc.get("style_spearman")
    direction = doc.get("fit", {}).get(st.get("direction", "direction_true_style")) if st else None
    ax = axes[2]
    agents = _load_agents(path.parent)
    if agents is not None and direction is not None:
        x = agents["style_mean"] @ np.asarray(direction)
        y = agents["true_style"]
        ok = np.isfinite(y)
        for t, colour, name in ((1, "tab:blue", "vehicles"), (3, "tab:orange", "cyclists")):
            sel = ok & (agents["agent_type"] == t)
            ax.scatter(y[sel], x[sel], s=5, color=colour, alpha=0.5, label=name)
        ax.set_xlabel("true style (generator)")
        ax.set_ylabel("s = w . E q(b)")
        ax.legend(fontsize=7)
        ax.set_title(f"style recovery, Spearman {_fmt(st)}", fontsize=8)
    else:
        ax.axis("off")
    fig.suptitle("style sweep (every agent replayed with its inferred latents; studied agents' s set)", fontsize=9)
    return _save(fig, path)


def _load_agents(study_or_out: Path):
    for base in (study_or_out, study_or_out.parent):
        got = _load(base / "cache" / "agents_val.npz")
        if got is not None:
            return got
    return None


def _examples(doc: dict, cache: Path, ex: dict, path: Path) -> Path:
    import matplotlib.pyplot as plt

    from niva.data.scenario import MapType

    mapping = doc.get("fit", {}).get("mapping") or []
    K = len(mapping)
    n = int(ex["count"])
    forced = {k: _load(cache / f"forced_k{k}.npz") for k in range(K)}
    unforced = _load(cache / "unforced.npz")
    fig, axes = plt.subplots(1, n, figsize=(5.0 * n, 5.0), squeeze=False)
    colours = plt.cm.tab10(np.arange(max(K, 1)) % 10)
    for e in range(n):
        ax = axes[0, e]
        pts, off, kinds = ex[f"e{e}_points"], ex[f"e{e}_offsets"], ex[f"e{e}_kinds"]
        hist, fut = ex[f"e{e}_history"], ex[f"e{e}_future"]
        row = int(ex[f"e{e}_row"])
        for i, kind in enumerate(kinds):
            p = pts[off[i]:off[i + 1]]
            ax.plot(p[:, 0], p[:, 1], color="#c8c8c8" if kind == MapType.LANE else "#404040",
                    lw=0.5 if kind == MapType.LANE else 0.9, zorder=1)
        others = ex[f"e{e}_others"]
        ax.scatter(others[:, 0], others[:, 1], s=6, color="#808080", zorder=2)
        drawn = [hist]
        if unforced is not None and f"example_{e}" in unforced:
            for r in unforced[f"example_{e}"]:
                ax.plot(r[:, 0], r[:, 1], color="#9a9a9a", lw=0.6, ls=":", zorder=3)
        for k in range(K):
            got = forced.get(k)
            if got is None or f"example_{e}" not in got:
                continue
            traj = got[f"example_{e}"]
            where = np.flatnonzero(got["rows"] == row)
            labels = got["labels"][where[0]] if len(where) else np.zeros(0, str)
            ok = int((labels == mapping[k]).sum())
            for i, r in enumerate(traj):
                ax.plot(r[:, 0], r[:, 1], color=colours[k], lw=1.0, alpha=0.85, zorder=4,
                        label=f"z={k} -> {mapping[k]} ({ok}/{len(labels)})" if i == 0 else None)
            drawn.append(traj.reshape(-1, 2))
        if len(fut):
            ax.plot(fut[:, 0], fut[:, 1], color="black", lw=0.9, ls="--", zorder=5)
            drawn.append(fut)
        ax.plot(hist[:, 0], hist[:, 1], color="black", lw=2.0, zorder=6)
        allp = np.concatenate(drawn)
        lo, hi = allp.min(0), allp.max(0)
        half = max(float((hi - lo).max()) / 2 + 10.0, 25.0)
        c = (lo + hi) / 2
        ax.set_xlim(c[0] - half, c[0] + half)
        ax.set_ylim(c[1] - half, c[1] + half)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
        truth = str(ex[f"e{e}_true_intention"])
        ax.set_title(f"scenario {ex[f'e{e}_scenario']}, agent {int(ex[f'e{e}_object'])}"
                     + (f" (true: {truth})" if truth else ""), fontsize=8)
        ax.legend(fontsize=6, loc="lower left")
    f = doc["forced_intention_success"]
    fig.suptitle(f"forced intentions (dotted grey: unconditioned, same seeds; dashed: the log). Success over all "
                 f"forced rollouts {_fmt(f)}", fontsize=9)
    return _save(fig, path)
