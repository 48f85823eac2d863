"""The statistics of an ablation table: 95 % intervals per cell, the paired difference to the reference row, a verdict.

Why these and not mean ± std: a researcher reads an ablation to learn whether a setting matters, so each row must
say how sure the number is and whether it differs from the reference at the budget it was measured with.

The unit of evidence is one (scenario, seed) value: ``values[s, k]`` for scenario ``s`` (the same validation
scenarios in every row) and seed ``k`` (the same seeds in every row: training seed and rollout seed). Both
intervals are percentile bootstraps with *two stages*: each replicate draws the seeds with replacement (K of K)
and, independently, the scenarios with replacement (S of S), and averages over the drawn (scenario, seed) pairs -
so the interval carries the scenario-to-scenario spread and the seed-to-seed spread (a seed that trained a better
model everywhere). The paired difference resamples the per-(scenario, seed) difference ``row - reference``, so the
scenario difficulty that both rows share cancels. With one seed the seed stage is a no-op. Where no per-scenario
values exist (a figure measured once per cell, e.g. CPU time, peak memory), the interval is a t-interval over
seeds (:func:`seed_interval`), and none with a single seed.

Verdicts (:func:`verdict`): the difference's interval lies entirely on the better side of 0 -> "better", entirely
on the worse side -> "worse", else "no detectable difference at this budget" (the interval covers 0: the data
cannot tell, which is not the same as "equal"). Which side is better is :data:`DIRECTION` per metric.

Pure functions of numpy arrays (seeded: the same table every time); no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

LEVEL = 0.95
N_BOOTSTRAP = 2000

BETTER, WORSE, NO_DIFFERENCE = "better", "worse", "no detectable difference at this budget"
# +1: higher is better; -1: lower is better. Metrics without an entry (the parameter count) get no verdict.
DIRECTION: dict[str, int] = {
    "realism_meta_metric": 1,
    "kinematic_metrics": 1,
    "interactive_metrics": 1,
    "map_based_metrics": 1,
    "min_ade": -1,
    "simulated_collision_rate": -1,
    "simulated_offroad_rate": -1,
    "simulated_traffic_light_violation_rate": -1,
    "ms_per_scenario": -1,
    "cpu_ms_per_scenario": -1,
    "peak_train_memory_mb": -1,
    "probe_peak_rss_mb": -1,
    "probe_peak_gpu_mb": -1,
    "train_wall_s": -1,
}


@dataclass(frozen=True)
class Interval:
    """A point estimate with its interval; ``method``: "bootstrap" (scenarios x seeds), "t" (over seeds) or "none"."""

    value: float
    lo: float | None
    hi: float | None
    method: str
    n_scenarios: int
    n_seeds: int

    @property
    def has_interval(self) -> bool:
        return self.lo is not None and self.hi is not None


def complete_scenarios(*matrices: np.ndarray) -> np.ndarray:
    """Row mask of the scenarios finite in every seed of every matrix (pairs are kept only when both sides exist)."""
    mask = np.ones(matrices[0].shape[0], dtype=bool)
    for m in matrices:
        mask &= np.isfinite(m).all(axis=1)
    return mask


def _draw_counts(n: int, n_boot: int, rng: np.random.Generator) -> np.ndarray:
    """[n_boot, n] how often each of ``n`` units is drawn in each replicate (n draws with replacement)."""
    if n == 1:
        return np.ones((n_boot, 1))
    return rng.multinomial(n, np.full(n, 1.0 / n), size=n_boot).astype(np.float64)


def bootstrap_replicates(values: np.ndarray, n_boot: int = N_BOOTSTRAP, seed: int = 0) -> np.ndarray:
    """[n_boot] two-stage replicate means of ``values[S, K]``: scenarios and seeds drawn independently with
    replacement; each replicate averages over the drawn (scenario, seed) pairs."""
    values = np.asarray(values, dtype=np.float64)
    if values.ndim != 2 or values.size == 0:
        raise ValueError(f"expected a non-empty [scenarios, seeds] matrix, got shape {values.shape}")
    n_s, n_k = values.shape
    rng = np.random.default_rng(seed)
    w_s = _draw_counts(n_s, n_boot, rng)  # [B, S]
    w_k = _draw_counts(n_k, n_boot, rng)  # [B, K]
    return np.einsum("bs,sk,bk->b", w_s, values, w_k) / (n_s * n_k)


def _percentiles(replicates: np.ndarray, level: float) -> tuple[float, float]:
    lo, hi = np.percentile(replicates, [100 * (1 - level) / 2, 100 * (1 + level) / 2])
    return float(lo), float(hi)


def bootstrap_interval(values: np.ndarray, *, n_boot: int = N_BOOTSTRAP, seed: int = 0,
                       level: float = LEVEL) -> Interval | None:
    """The mean of ``values[S, K]`` over its complete scenarios and its two-stage percentile interval; None when
    fewer than 2 complete scenarios remain (an interval needs a spread to resample)."""
    values = np.asarray(values, dtype=np.float64)
    kept = values[complete_scenarios(values)]
    if kept.shape[0] < 2:
        return None
    lo, hi = _percentiles(bootstrap_replicates(kept, n_boot, seed), level)
    return Interval(float(kept.mean()), lo, hi, "bootstrap", kept.shape[0], kept.shape[1])


def paired_difference(row: np.ndarray, reference: np.ndarray, *, n_boot: int = N_BOOTSTRAP, seed: int = 0,
                      level: float = LEVEL) -> Interval | None:
    """``row - reference`` on the same [scenario, seed] grid: the mean difference over the scenarios complete on
    both sides and its two-stage percentile interval; None when the shapes differ or < 2 scenarios are left."""
    row, reference = np.asarray(row, dtype=np.float64), np.asarray(reference, dtype=np.float64)
    if row.shape != reference.shape:
        return None
    mask = complete_scenarios(row, reference)
    return bootstrap_interval(row[mask] - reference[mask], n_boot=n_boot, seed=seed, level=level)


def seed_interval(values: np.ndarray, level: float = LEVEL) -> Interval | None:
    """Mean over seeds and its t-interval (``mean ± t_{n-1} s / sqrt(n)``); no interval with one finite value,
    None with none. For figures measured once per cell (no per-scenario values to resample)."""
    from scipy import stats

    xs = np.asarray([v for v in np.ravel(values) if math.isfinite(v)], dtype=np.float64)
    if xs.size == 0:
        return None
    mean = float(xs.mean())
    if xs.size == 1:
        return Interval(mean, None, None, "none", 0, 1)
    half = float(stats.t.ppf((1 + level) / 2, xs.size - 1) * xs.std(ddof=1) / math.sqrt(xs.size))
    return Interval(mean, mean - half, mean + half, "t", 0, int(xs.size))


def verdict(difference: Interval | None, metric: str) -> str | None:
    """"better" / "worse" / "no detectable difference at this budget" for ``row - reference`` of ``metric``;
    None when the metric has no direction or the difference has no interval."""
    direction = DIRECTION.get(metric)
    if direction is None or difference is None or not difference.has_interval:
        return None
    lo, hi = difference.lo * direction, difference.hi * direction
    lo, hi = min(lo, hi), max(lo, hi)
    if lo > 0:
        return BETTER
    if hi < 0:
        return WORSE
    return NO_DIFFERENCE
