"""The controllability study's "cost of control": WOSAC figures (fast engine) of rollouts made under controls.

:func:`score` gives one row per scenario with the fields below (the fast engine's official-format dict, as
``niva eval-val`` scores); :func:`mean_entry` and :func:`paired_difference` turn rows into ``{value, ci95, n}``
with a scenario bootstrap (the unit ``eval-val``'s CIs use too).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

FIELDS = ("metametric", "min_average_displacement_error", "average_displacement_error",
          "simulated_collision_rate", "simulated_offroad_rate", "simulated_traffic_light_violation_rate")


def score(protos: Sequence, rollouts: Sequence, config: str = "2024") -> tuple[list[dict], dict[str, str]]:
    """Fast-engine rows (``scenario_id`` + :data:`FIELDS`) for (Scenario proto, Rollouts) pairs, and the errors
    {scenario_id: message} of the scenarios it could not score (left out of the rows)."""
    from niva.wosac.fast import score_scenarios

    errors: dict[str, str] = {}
    rows = score_scenarios(list(protos), list(rollouts), config,
                           on_error=lambda sid, exc: errors.__setitem__(sid, str(exc)))
    return [{"scenario_id": r["scenario_id"], **{f: float(r[f]) for f in FIELDS}} for r in rows], errors


def _ci(samples: list[float]) -> list[float] | None:
    return [float(np.percentile(samples, 2.5)), float(np.percentile(samples, 97.5))] if samples else None


def mean_entry(rows: Sequence[dict], field: str, n_resamples: int = 1000, seed: int = 0) -> dict[str, Any]:
    """Mean of ``field`` over the scenarios, with a scenario bootstrap 95 % interval."""
    v = np.array([r[field] for r in rows if r.get(field) == r.get(field)], np.float64)
    if len(v) == 0:
        return {"value": None, "ci95": None, "n": 0, "unit": "scenario"}
    rng = np.random.default_rng(seed)
    boot = [float(v[rng.integers(0, len(v), len(v))].mean()) for _ in range(n_resamples)]
    return {"value": float(v.mean()), "ci95": _ci(boot), "n": len(v), "unit": "scenario"}


def paired_difference(rows_a: Sequence[dict], rows_b: Sequence[dict], field: str, n_resamples: int = 1000,
                      seed: int = 0) -> dict[str, Any]:
    """Mean of ``a - b`` over the scenarios both hold (matched by id), with a paired scenario bootstrap."""
    by_b = {r["scenario_id"]: r for r in rows_b}
    d = np.array([float(r[field]) - float(by_b[r["scenario_id"]][field]) for r in rows_a
                  if r["scenario_id"] in by_b], np.float64)
    d = d[np.isfinite(d)]
    if len(d) == 0:
        return {"value": None, "ci95": None, "n": 0, "unit": "scenario"}
    rng = np.random.default_rng(seed)
    boot = [float(d[rng.integers(0, len(d), len(d))].mean()) for _ in range(n_resamples)]
    return {"value": float(d.mean()), "ci95": _ci(boot), "n": len(d), "unit": "scenario"}
