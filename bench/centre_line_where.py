"""How often a policy's vehicles cross a solid yellow centre line, against the log's: the failure the sampler's
centre-line guard (``SamplerOptions.centre_line_guard``) is for.

    python bench/centre_line_where.py reports/eval-val/niva/rollouts [--data "data/synth/validation/*"] [--max 64]

Every simulated vehicle (evaluated or not), its path from "now" (the log's valid steps; each rollout's 80 steps)
tested segment by segment against the map's SOLID_SINGLE / SOLID_DOUBLE_YELLOW road lines: a proper crossing of
the centre's path, not a box touching the line. What found the 2.7 % of the shipped model's vehicle rollouts that
cross into the oncoming lanes on curves, which no logged vehicle does (README "Levers").
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402


def _orient(p: np.ndarray, q: np.ndarray, r: np.ndarray) -> np.ndarray:
    return (q[..., 0] - p[..., 0]) * (r[..., 1] - p[..., 1]) - (q[..., 1] - p[..., 1]) * (r[..., 0] - p[..., 0])


def crosses(path: np.ndarray, lines: np.ndarray) -> np.ndarray:
    """bool [...]: whether the polyline ``path`` [..., T, 2] properly crosses any segment of ``lines`` [S, 2, 2]."""
    if len(lines) == 0 or path.shape[-2] < 2:
        return np.zeros(path.shape[:-2], bool)
    a, b = path[..., :-1, None, :], path[..., 1:, None, :]  # [..., T-1, 1, 2]
    c, d = lines[:, 0], lines[:, 1]  # [S, 2]
    hit = (_orient(a, b, c) * _orient(a, b, d) < 0) & (_orient(c, d, a) * _orient(c, d, b) < 0)
    return hit.any(axis=(-1, -2))


def centre_lines(scenario_map) -> np.ndarray:
    """Segments [S, 2, 2] (world x, y) of a ``MapPolylines``' solid yellow road lines (the centre-line guard's)."""
    from niva.sim.road_guard import guarded_features

    segs = []
    for f in np.flatnonzero(guarded_features(scenario_map, centre_lines=True)):
        p = scenario_map.polyline(f)[:, :2].astype(np.float64)
        if len(p) > 1:
            segs.append(np.stack([p[:-1], p[1:]], axis=1))
    return np.concatenate(segs) if segs else np.zeros((0, 2, 2))


def main() -> int:
    from bench.where_common import parse_where_args
    from niva.data.scenario import AgentType, scenario_from_proto
    from niva.wosac.rollout_folder import logged_with_rollouts
    from niva.wosac.submission import from_scenario_rollouts

    args = parse_where_args(__doc__)
    log_hits = log_n = sim_hits = sim_n = scenes_with_lines = 0
    for scenario, scenario_rollouts in logged_with_rollouts(args.data, args.rollouts, args.max):
        arrays = scenario_from_proto(scenario)
        lines = centre_lines(arrays.map)
        scenes_with_lines += bool(len(lines))
        ro = from_scenario_rollouts(scenario_rollouts)
        tr, now = arrays.tracks, arrays.current_time_index
        index = {int(o): i for i, o in enumerate(tr.object_id)}
        traj = np.asarray(ro.trajectory, np.float64)  # [R, N, 80, 4]
        for j, obj in enumerate(ro.object_id):
            i = index[int(obj)]
            if tr.object_type[i] != AgentType.VEHICLE:
                continue
            ok = tr.valid[i, now:]
            log_hits += int(crosses(np.stack([tr.x[i, now:][ok], tr.y[i, now:][ok]], -1), lines))
            log_n += 1
            start = np.broadcast_to(np.array([tr.x[i, now], tr.y[i, now]]), (traj.shape[0], 1, 2))
            hits = crosses(np.concatenate([start, traj[:, j, :, :2]], axis=1), lines)
            sim_hits, sim_n = sim_hits + int(hits.sum()), sim_n + len(hits)
    print(f"scenarios with a solid yellow line: {scenes_with_lines}")
    print(f"vehicles crossing one: log {log_hits}/{log_n} = {log_hits / max(log_n, 1):.4f}, "
          f"rollouts {sim_hits}/{sim_n} = {sim_hits / max(sim_n, 1):.4f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
