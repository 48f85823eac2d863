"""The controllability study's figures from its intermediate results (pure functions; ``niva control-study``).

Every figure is ``{value, ci95, n, n_scenarios, ...}`` for vehicles and cyclists together, with ``by_type``
(``vehicle``, ``cyclist``) beside it; ``ci95`` is a scenario bootstrap (``control_stats.cluster_bootstrap``).
How each one is computed is in the docstring of the function that makes it, and in README "Controllability
study".
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from niva.data.lane_graph import MANOEUVRES, UNDECIDED, manoeuvre_code
from niva.sim.control_stats import (
    contingency,
    estimate,
    kmeans_labels,
    majority_mapping,
    monotone,
    nmi,
    ridge_direction,
    slopes,
    spearman,
)
from niva.sim.control_study import STUDY_TYPES, AgentTable

TARGETS = {"intention_nmi": 0.6, "style_spearman": 0.8, "forced_intention_success": 0.9,
           "style_monotonic_fraction": 0.9}
RATE_TOLERANCE = 0.02  # forced intentions: collision and offroad within this of unconditioned sampling
DECIDED_LABELS = tuple(MANOEUVRES)


def _by_type(make, types: np.ndarray) -> dict[str, Any]:
    """``make(rows)`` for all rows and per studied type."""
    out = make(np.arange(len(types)))
    out["by_type"] = {name: make(np.flatnonzero(types == t)) for t, name in STUDY_TYPES.items()}
    return out


def _entry(stat, groups, rows, n_resamples, seed, **extra):
    rows = np.asarray(rows, np.int64)
    g = np.asarray(groups)[rows]
    return estimate(lambda idx: stat(rows[idx]), list(g), n_resamples, seed, **extra)


# ================================================================================================ fits


def fit_controls(train: AgentTable, num_intentions: int, ridge: float = 1e-2) -> dict[str, Any]:
    """What the study learns on the TRAINING split only.

    - ``mapping``: learned intention k -> manoeuvre, the most frequent true intention among the training agents
      whose ``argmax q(z)`` is k; without ground truth (a real data set) the most frequent lane-graph label of
      their logged future (``undecided`` / ``other`` left out) instead (``mapping_source`` says which).
    - ``direction_true_style``: unit ridge coefficients of the true style on ``E q(b)`` (vehicles and cyclists
      with a known true style); ``direction_speed``: of the mean logged future speed on ``E q(b)`` (vehicles:
      the target ``niva.sim.control.fit_style_direction`` uses, here on all training vehicles of the table).
    """
    out: dict[str, Any] = {"n_agents": len(train), "n_scenarios": len(set(train.scenario_id.tolist()))}
    k = train.intention
    known = train.true_intention != ""
    if known.any():
        mapping = majority_mapping(k[known], train.true_intention[known], num_intentions)
        out["mapping_source"] = "true intention (majority of the training agents of each k)"
        labels = train.true_intention[known]
        kk = k[known]
    else:
        decided = np.isin(train.log_label, DECIDED_LABELS)
        mapping = majority_mapping(k[decided], train.log_label[decided], num_intentions)
        out["mapping_source"] = "lane-graph label of the logged future (majority; no ground truth)"
        labels = train.log_label[decided]
        kk = k[decided]
    out["mapping"] = mapping
    out["mapping_counts"] = {str(i): int((kk == i).sum()) for i in range(num_intentions)}
    out["mapping_purity"] = {str(i): (float((labels[kk == i] == mapping[i]).mean()) if (kk == i).any() else None)
                             for i in range(num_intentions)}
    styled = np.isfinite(train.true_style)
    out["direction_true_style"] = None
    if styled.sum() >= 8:
        w = ridge_direction(train.style_mean[styled], train.true_style[styled], ridge)
        out["direction_true_style"] = [float(v) for v in w]
        out["spearman_true_style_train"] = spearman(train.style_mean[styled] @ w, train.true_style[styled])
        out["n_true_style"] = int(styled.sum())
    veh = (train.agent_type == 1) & np.isfinite(train.future_speed)
    out["direction_speed"] = None
    if veh.sum() >= 8:
        w = ridge_direction(train.style_mean[veh], train.future_speed[veh], ridge)
        out["direction_speed"] = [float(v) for v in w]
        out["n_speed"] = int(veh.sum())
    out["ridge"] = ridge
    return out


# ================================================================================================ intentions


def labelled_codes(val: AgentTable) -> np.ndarray:
    """Each agent's code under the posterior a model trained with weak intention labels uses
    (``Niva.labelled_posterior``): the index of its logged future's lane-graph label in ``MANOEUVRES`` where it has
    one, else ``argmax q(z)`` (the E-step)."""
    codes = [manoeuvre_code(str(lab)) for lab in val.log_label]
    return np.array([c if c >= 0 else int(k) for c, k in zip(codes, val.intention)], np.int64)


def intention_measures(val: AgentTable, num_intentions: int, n_resamples: int = 1000, seed: int = 0,
                       labelled: bool = False) -> dict:
    """NMI of ``argmax q(z)`` (E-step on the logged trajectory) against the true intention, over the validation
    agents with a known one; the baseline: NMI of a k-means clustering (K = ``num_intentions`` of the model,
    seeded, 10 restarts) of the logged future end points in each agent's frame at the current step (fitted on
    the same agents, vehicles and cyclists together; the bootstrap resamples scenarios with the clusters fixed);
    a reference: NMI of the lane-graph label of the logged future. Contingency tables for the heat map."""
    rows = np.flatnonzero(val.true_intention != "")
    sub = val.subset(rows)
    truth = sub.true_intention
    k = sub.intention
    groups = sub.scenario_id
    types = sub.agent_type
    clusters = kmeans_labels(sub.end_local, num_intentions, seed) if len(sub) else np.zeros(0, np.int64)

    def nmi_of(labels):
        return lambda r: _entry(lambda idx: nmi(labels[idx], truth[idx]), groups, r, n_resamples, seed)

    model = _by_type(nmi_of(k), types)
    columns = list(MANOEUVRES)
    table, _, _ = contingency(k.tolist(), truth.tolist(), list(range(num_intentions)), columns)
    model["contingency"] = {"rows": [f"k={i}" for i in range(num_intentions)], "columns": columns,
                            "counts": table.tolist()}
    base = _by_type(nmi_of(clusters), types)
    btable, _, _ = contingency(clusters.tolist(), truth.tolist(), list(range(num_intentions)), columns)
    base["contingency"] = {"rows": [f"cluster {i}" for i in range(num_intentions)], "columns": columns,
                           "counts": btable.tolist()}
    base["name"] = f"k-means (K={num_intentions}, seed {seed}) of the logged future end points, agent frame"
    ref = _by_type(nmi_of(sub.log_label), types)
    ref["name"] = "lane-graph label of the logged future (not a model)"
    out = {"model": model, "baseline": base, "reference": ref}
    if labelled:  # the training posterior: labels where the lane graph reads one, the E-step elsewhere
        out["labelled"] = _by_type(nmi_of(labelled_codes(sub)), types)
        out["labelled"]["name"] = "the training posterior: lane-graph label where it reads one, else argmax q(z)"
    return out


# ================================================================================================ style


MIN_REFERENCE_AGENTS = 50  # training agents with a true style the supervised reference needs


def supervised_style_prediction(train: AgentTable, val: AgentTable, seed: int = 0) -> np.ndarray | None:
    """The true style of every validation agent as predicted by gradient-boosted trees (scikit-learn's
    ``HistGradientBoostingRegressor``, 300 iterations, learning rate 0.05) fitted on the training agents'
    ``log_summary`` -> true style; None with fewer than ``MIN_REFERENCE_AGENTS`` of them. Why: it says how much
    of the style the logged trajectory reveals at all to a model told the answer on the training split - the
    reference a learned ``q(b)`` is judged beside (not a model of NIVA's; it needs the truth)."""
    from sklearn.ensemble import HistGradientBoostingRegressor

    known = np.isfinite(train.true_style)
    if known.sum() < MIN_REFERENCE_AGENTS or not len(val):
        return None
    reg = HistGradientBoostingRegressor(max_iter=300, learning_rate=0.05, random_state=seed)
    reg.fit(train.log_summary[known], train.true_style[known])
    return reg.predict(val.log_summary)


def style_measures(val: AgentTable, fit: dict, n_resamples: int = 1000, seed: int = 0,
                   supervised: np.ndarray | None = None) -> dict:
    """Spearman of the true style against ``s = w . E q(b)`` (``w`` from the training split, see
    :func:`fit_controls`) over the validation agents with a known true style, for both directions; the
    baseline: Spearman of the raw mean logged speed (all valid steps, history and future); with ``supervised``
    (``supervised_style_prediction``, one value per row of ``val``) the reference ``reference_supervised``."""
    rows = np.flatnonzero(np.isfinite(val.true_style))
    sub = val.subset(rows)
    truth, groups, types = sub.true_style, sub.scenario_id, sub.agent_type

    def rho_of(x):
        return lambda r: _entry(lambda idx: spearman(x[idx], truth[idx]), groups, r, n_resamples, seed)

    out: dict[str, Any] = {}
    for name in ("direction_true_style", "direction_speed"):
        w = fit.get(name)
        out[name] = None if w is None else _by_type(rho_of(sub.style_mean @ np.asarray(w)), types)
    out["baseline"] = _by_type(rho_of(sub.mean_speed), types)
    out["baseline"]["name"] = "raw mean logged speed (all valid steps)"
    out["reference_supervised"] = None
    if supervised is not None:
        out["reference_supervised"] = _by_type(rho_of(np.asarray(supervised)[rows]), types)
        out["reference_supervised"]["name"] = ("gradient-boosted trees on summaries of the logged trajectory, "
                                               "fitted to the true style on the training split")
    return out


# ================================================================================================ forced intention


def forced_items(val: AgentTable, mapping: Sequence[str | None]) -> dict[int, np.ndarray]:
    """k -> rows of the validation table whose lane makes the manoeuvre mapped to k feasible."""
    out = {}
    for k, m in enumerate(mapping):
        if m is None or m not in MANOEUVRES:
            out[k] = np.zeros(0, np.int64)
            continue
        out[k] = np.flatnonzero(val.feasible[:, MANOEUVRES.index(m)])
    return out


def forced_measures(val: AgentTable, mapping: Sequence[str | None], forced: dict[int, dict],
                    unforced_labels: np.ndarray | None, n_resamples: int = 1000, seed: int = 0) -> dict:
    """Success of forced intentions: for every (agent, k) whose mapped manoeuvre is feasible, the fraction of its
    rollouts under ``z = k`` whose lane-graph label is that manoeuvre; ``value`` = the mean over all such rollouts
    (every (agent, k) has the same number). ``among_decided``: the same with the rollouts that end ``undecided``
    (waiting before a junction / in a queue) left out. ``chance``: the same agents' *unconditioned* rollouts
    (same seeds) labelled with the forced manoeuvre: how often it happens anyway.

    ``forced[k]``: {"rows": rows of ``val``, "labels": str [n_k, R]}; ``unforced_labels``: str [len(val), R]."""
    item_rows, item_k, hits, decided, chance = [], [], [], [], []
    for k, res in sorted(forced.items()):
        m = mapping[k]
        for row, labs in zip(res["rows"], res["labels"]):
            item_rows.append(int(row))
            item_k.append(k)
            hits.append(float(np.mean(labs == m)))
            dec = labs != UNDECIDED
            decided.append((float((labs[dec] == m).sum()), float(dec.sum())))
            chance.append(float(np.mean(unforced_labels[row] == m)) if unforced_labels is not None else np.nan)
    item_rows = np.asarray(item_rows, np.int64)
    hits = np.asarray(hits)
    dec = np.asarray(decided).reshape(-1, 2)
    chance = np.asarray(chance)
    groups = val.scenario_id[item_rows] if len(item_rows) else np.zeros(0, str)
    types = val.agent_type[item_rows] if len(item_rows) else np.zeros(0, np.int64)
    R = int(forced[min(forced)]["labels"].shape[1]) if forced and any(len(v["rows"]) for v in forced.values()) else 0

    def make(stat):
        return lambda r: _entry(stat, groups, r, n_resamples, seed)

    out = _by_type(make(lambda idx: float(hits[idx].mean()) if len(idx) else float("nan")), types)
    out["n_rollouts"] = int(len(hits) * R)
    out["n_agents"] = len(set(item_rows.tolist()))
    out["unit_n"] = "(agent, k) pairs"
    out["among_decided"] = _by_type(make(lambda idx: float(dec[idx, 0].sum() / dec[idx, 1].sum())
                                         if len(idx) and dec[idx, 1].sum() > 0 else float("nan")), types)
    out["undecided_fraction"] = float(1 - dec[:, 1].sum() / max(1, len(hits) * R)) if len(hits) else None
    out["chance"] = _by_type(make(lambda idx: float(np.nanmean(chance[idx])) if len(idx) else float("nan")), types)
    per_m: dict[str, Any] = {}
    labels_all = [str(m) for m in MANOEUVRES] + [UNDECIDED, "other"]
    confusion = {}
    for m in MANOEUVRES:
        ks = [k for k, mm in enumerate(mapping) if mm == m and k in forced]
        if not ks:
            continue
        sel = np.flatnonzero(np.isin(np.asarray(item_k), ks))
        per_m[m] = {**make(lambda idx: float(hits[idx].mean()) if len(idx) else float("nan"))(sel), "k": ks}
        labs = np.concatenate([forced[k]["labels"].reshape(-1) for k in ks]) if ks else np.zeros(0, str)
        confusion[m] = {lab: int((labs == lab).sum()) for lab in labels_all}
    out["by_manoeuvre"] = per_m
    out["performed"] = confusion  # forced manoeuvre -> how many rollouts got each label
    return out


def classifier_check(val: AgentTable) -> dict:
    """How the lane-graph classifier reads the LOGGED futures against the true intention: its accuracy over all
    agents with a known intention and over those it does not call ``undecided``; the ceiling of what a forced
    rollout could be credited with if it behaved like the log."""
    known = val.true_intention != ""
    lab, truth = val.log_label[known], val.true_intention[known]
    dec = lab != UNDECIDED
    table, rows, cols = contingency(truth.tolist(), lab.tolist(), list(MANOEUVRES),
                                    list(MANOEUVRES) + [UNDECIDED, "other"])
    return {"accuracy": float((lab == truth).mean()) if len(lab) else None,
            "accuracy_decided": float((lab[dec] == truth[dec]).mean()) if dec.any() else None,
            "undecided_fraction": float((~dec).mean()) if len(lab) else None, "n": int(known.sum()),
            "confusion": {"rows": rows, "columns": cols, "counts": table.tolist()}}


# ================================================================================================ style sweep


def sweep_measures_summary(val: AgentTable, styles: Sequence[float], free: np.ndarray, headway: np.ndarray,
                           mean_speed: np.ndarray, n_resamples: int = 1000, seed: int = 0) -> dict:
    """The style sweep (common seeds for every ``s``): per agent the rollout means of free-flow speed
    [n, S] / time headway / mean speed. ``speed_monotonic_fraction``: agents whose free-flow speed rises at
    every step of ``s`` (over the agents with a free-flow speed at every ``s``); ``headway_monotonic_fraction``:
    whose headway falls at every step (over those with a headway at every ``s``); ``value`` (the
    ``style_monotonic_fraction``): both, an agent without a headway at some ``s`` judged on speed alone;
    ``speed_per_unit_s``: the mean least-squares slope of free-flow speed against ``s`` (m/s per unit)."""
    s = list(styles)
    groups, types = val.scenario_id, val.agent_type
    has_free = np.isfinite(free).all(1)
    has_head = np.isfinite(headway).all(1)
    up = monotone(free, True)
    down = monotone(headway, False)
    both = up & (down | ~has_head)
    slope = slopes(free, s)
    slope_mean = slopes(mean_speed, s)

    def frac(ok, base):
        return lambda r: _entry(lambda idx: float(ok[idx].mean()) if len(idx) else float("nan"), groups,
                                r[base[r]], n_resamples, seed)

    def avg(x):
        return lambda r: _entry(lambda idx: float(np.nanmean(x[idx])) if np.isfinite(x[idx]).any() else float("nan"),
                                groups, r[np.isfinite(x[r])], n_resamples, seed)

    out = _by_type(frac(both, has_free), types)
    out["speed_monotonic_fraction"] = _by_type(frac(up, has_free), types)
    out["headway_monotonic_fraction"] = _by_type(frac(down, has_head), types)
    out["speed_per_unit_s"] = _by_type(avg(slope), types)
    out["mean_speed_per_unit_s"] = _by_type(avg(slope_mean), types)
    out["styles"] = s
    out["curves"] = {"free_speed": np.nanmean(free, 0).tolist() if len(free) else [],
                     "headway": np.nanmean(np.where(np.isfinite(headway), headway, np.nan), 0).tolist()
                     if has_head.any() else [],
                     "mean_speed": np.nanmean(mean_speed, 0).tolist() if len(mean_speed) else []}
    return out
