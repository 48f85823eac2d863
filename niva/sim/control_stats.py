"""The statistics of the controllability study (``niva control-study``): plain numpy functions, no model.

- :func:`nmi`: normalised mutual information with the arithmetic-mean normalisation,
  ``I(U; V) / ((H(U) + H(V)) / 2)`` (natural logs; scikit-learn's ``normalized_mutual_info_score`` default); 1 for
  two labelings that are the same partition, 0 for independent ones (a finite sample of independent labels gives
  a small positive value, about ``(|U| - 1)(|V| - 1) / (2 n ln 2)`` bits' worth).
- :func:`cluster_bootstrap`: a 95 % percentile interval from resampling *scenarios* with replacement (agents of
  one scenario share a map, signals and each other, so they are not independent draws), the statistic recomputed
  on the agents of each resample.
- :func:`ridge_direction`: the unit coefficient vector of a ridge regression (the style direction ``w``).
- :func:`monotone`: strictly monotone rows of a sweep.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np


def contingency(a: Sequence, b: Sequence, a_labels: Sequence | None = None,
                b_labels: Sequence | None = None) -> tuple[np.ndarray, list, list]:
    """Counts [len(a_labels), len(b_labels)] of the pairs (a_i, b_i); labels default to the sorted values seen."""
    a = list(a)
    b = list(b)
    a_labels = sorted(set(a)) if a_labels is None else list(a_labels)
    b_labels = sorted(set(b)) if b_labels is None else list(b_labels)
    ia = {v: i for i, v in enumerate(a_labels)}
    ib = {v: i for i, v in enumerate(b_labels)}
    table = np.zeros((len(a_labels), len(b_labels)), np.int64)
    for x, y in zip(a, b):
        if x in ia and y in ib:
            table[ia[x], ib[y]] += 1
    return table, a_labels, b_labels


def _entropy(counts: np.ndarray) -> float:
    n = counts.sum()
    p = counts[counts > 0] / n
    return float(-(p * np.log(p)).sum())


def nmi_from_table(table: np.ndarray) -> float:
    n = table.sum()
    if n == 0:
        return float("nan")
    hu, hv = _entropy(table.sum(1)), _entropy(table.sum(0))
    if hu == 0 and hv == 0:
        return 1.0  # one cluster and one class: the same (trivial) partition
    pij = table / n
    outer = np.outer(table.sum(1), table.sum(0)) / n ** 2
    nz = pij > 0
    mi = float((pij[nz] * np.log(pij[nz] / outer[nz])).sum())
    return max(0.0, mi / ((hu + hv) / 2))


def nmi(a: Sequence, b: Sequence) -> float:
    """Normalised mutual information of two labelings of the same items (see the module docstring)."""
    if len(a) != len(b):
        raise ValueError(f"nmi: {len(a)} labels against {len(b)}")
    table, _, _ = contingency(a, b)
    return nmi_from_table(table)


def spearman(a: Sequence[float], b: Sequence[float]) -> float:
    """Spearman rank correlation (average ranks for ties); NaN pairs dropped; NaN when under 3 pairs remain."""
    from scipy.stats import rankdata

    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    ok = np.isfinite(a) & np.isfinite(b)
    if ok.sum() < 3:
        return float("nan")
    ra, rb = rankdata(a[ok]), rankdata(b[ok])
    if ra.std() == 0 or rb.std() == 0:
        return float("nan")
    return float(np.corrcoef(ra, rb)[0, 1])


def kmeans_labels(x: np.ndarray, k: int, seed: int = 0) -> np.ndarray:
    """k-means (k-means++ initialisation, 10 restarts, ``seed``) cluster of each row of ``x`` [n, d]."""
    from sklearn.cluster import KMeans

    x = np.asarray(x, np.float64)
    k = max(1, min(int(k), len(np.unique(x, axis=0))))
    return KMeans(n_clusters=k, n_init=10, random_state=int(seed)).fit_predict(x).astype(np.int64)


def majority_mapping(clusters: Sequence[int], labels: Sequence[str], num_clusters: int) -> list[str | None]:
    """For each cluster 0..num_clusters-1 the most frequent label among its members (None if it has none; ties go
    to the label first in sorted order)."""
    out: list[str | None] = []
    clusters = np.asarray(clusters)
    labels = np.asarray(labels, dtype=object)
    for k in range(num_clusters):
        members = labels[clusters == k]
        if len(members) == 0:
            out.append(None)
            continue
        values, counts = np.unique(members.astype(str), return_counts=True)
        out.append(str(values[np.argmax(counts)]))
    return out


def ridge_direction(x: np.ndarray, y: np.ndarray, ridge: float = 1e-2) -> np.ndarray:
    """Unit vector of the ridge coefficients of ``y`` on ``x`` (centred; penalty ``ridge * n``), signed so that a
    larger ``x . w`` predicts a larger ``y``."""
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    if len(y) < 2:
        raise ValueError(f"a direction needs at least 2 agents, got {len(y)}")
    xm, ym = x.mean(0), y.mean()
    a = (x - xm).T @ (x - xm) + ridge * len(y) * np.eye(x.shape[1])
    w = np.linalg.solve(a, (x - xm).T @ (y - ym))
    return w / max(float(np.linalg.norm(w)), 1e-12)


def group_index(groups: Sequence) -> list[np.ndarray]:
    """Row indices of each distinct group (first-seen order)."""
    order: dict = {}
    for i, g in enumerate(groups):
        order.setdefault(g, []).append(i)
    return [np.asarray(v, np.int64) for v in order.values()]


def cluster_bootstrap(stat: Callable[[np.ndarray], float], groups: Sequence, n_resamples: int = 1000,
                      seed: int = 0, level: float = 0.95) -> list[float] | None:
    """Percentile interval of ``stat(rows)`` over resamples of whole groups (scenarios) with replacement.
    None when there are no rows; NaN statistics of a resample are dropped."""
    parts = group_index(groups)
    if not parts:
        return None
    rng = np.random.default_rng(seed)
    values = []
    for _ in range(int(n_resamples)):
        pick = rng.integers(0, len(parts), len(parts))
        v = stat(np.concatenate([parts[p] for p in pick]))
        if not math.isnan(v):
            values.append(v)
    if not values:
        return None
    lo, hi = 100 * (1 - level) / 2, 100 * (1 + level) / 2
    return [float(np.percentile(values, lo)), float(np.percentile(values, hi))]


def estimate(stat: Callable[[np.ndarray], float], groups: Sequence, n_resamples: int = 1000, seed: int = 0,
             **extra: Any) -> dict[str, Any]:
    """``{value, ci95, n, n_scenarios, ...extra}`` of ``stat`` over all rows and its scenario bootstrap."""
    rows = np.arange(len(groups))
    value = stat(rows) if len(rows) else float("nan")
    ci = cluster_bootstrap(stat, groups, n_resamples, seed) if len(rows) else None
    return {"value": _clean(value), "ci95": ci, "n": len(rows), "n_scenarios": len(set(groups)), **extra}


def _clean(v: float) -> float | None:
    v = float(v)
    return None if math.isnan(v) else v


def monotone(values: np.ndarray, increasing: bool = True) -> np.ndarray:
    """bool [n]: rows of ``values`` [n, S] that strictly rise (fall) at every step; False where any is NaN."""
    v = np.asarray(values, np.float64)
    d = np.diff(v, axis=1)
    ok = np.isfinite(v).all(1)
    return ok & ((d > 0).all(1) if increasing else (d < 0).all(1))


def slopes(values: np.ndarray, s: Sequence[float]) -> np.ndarray:
    """Least-squares slope of each row of ``values`` [n, S] against ``s`` (NaN where a row has a NaN)."""
    v = np.asarray(values, np.float64)
    s = np.asarray(s, np.float64)
    sc = s - s.mean()
    out = ((v - v.mean(1, keepdims=True)) * sc).sum(1) / (sc ** 2).sum()
    return np.where(np.isfinite(v).all(1), out, np.nan)
