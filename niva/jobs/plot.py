"""``niva plot`` as a function: one PNG per scenario with the map, history, the rollouts of every sim agent and the
logged future (``niva.wosac.plot``), titled with a run's scores when its metrics table is given."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any


def plot(data, rollouts: str | os.PathLike, out: str | os.PathLike, *, scenarios: Sequence[str] | None = None,
         max_plots: int = 4, metrics: Path | None = None) -> list[Path]:
    """The PNGs of ``scenarios`` (default: the first ``max_plots`` of ``data`` with a rollout file) under ``out``;
    ``metrics``: a run's ``scenario_metrics.csv``/``.parquet``. An empty list: no scenario has a rollout file."""
    from niva.wosac.plot import plot_dataset

    return plot_dataset(data, rollouts, out, scenario_ids=scenarios, max_plots=max_plots,
                        metrics_by_id=_metrics_by_id(metrics))


def _metrics_by_id(path: Path | None) -> dict[str, dict[str, Any]]:
    if path is None:
        return {}
    import pandas as pd

    df = pd.read_parquet(path) if path.suffix == ".parquet" else pd.read_csv(path)
    return {str(r["scenario_id"]): r for r in df.to_dict("records")}
