"""``niva inspect`` as a function: one summary record per scenario of WOMD Scenario TFRecord files.

The record (:func:`summarize`) holds scenario id, number of tracks / sim agents / evaluation agents, current time
index, number of steps, map feature counts per type, number of dynamic map states and the map's bounding box; it is
also the JSON schema of ``niva inspect --json``.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from typing import Any


def summarize(arrays, path: str, record_index: int) -> dict[str, Any]:
    """The inspect record of one scenario (also the JSON schema of ``--json``)."""
    bounds = arrays.map.bounds()
    return {
        "file": path,
        "record_index": record_index,
        "scenario_id": arrays.scenario_id,
        "num_tracks": arrays.tracks.num_tracks,
        "num_sim_agents": int(arrays.is_sim_agent.sum()),
        "num_eval_agents": int(arrays.is_eval_agent.sum()),
        "current_time_index": arrays.current_time_index,
        "num_steps": arrays.num_steps,
        "map_features": arrays.map.counts_by_type(),
        "num_map_points": int(len(arrays.map.points)),
        "num_dynamic_map_states": arrays.num_dynamic_map_states,
        "num_signal_lanes": arrays.signals.num_lanes,
        "map_bbox": None if bounds is None else [round(v, 3) for v in bounds],
    }


def scenario_summaries(path: str | os.PathLike, *, skip_corrupt: bool = False,
                       on_skip: Callable[[Exception], None] | None = None) -> Iterator[dict[str, Any]]:
    """The record of each scenario of one file, as it is read. A corrupt record (without ``skip_corrupt``) raises;
    each skipped one goes to ``on_skip`` (a ``niva.data.tfrecord.SkipTally`` counts them)."""
    from niva.data.womd import iter_scenario_arrays

    for index, arrays in iter_scenario_arrays(path, skip_corrupt, on_skip):
        yield summarize(arrays, str(path), index)
