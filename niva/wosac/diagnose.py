"""Where a policy is unrealistic, per agent type: behaviour statistics of its rollouts against the log.

The meta-metric says *how* realistic a policy is; these figures say *where* it is not: agents that stood still
through the history and in the log but drift off in the rollouts, spins and loops, speed bias, displacement
errors - per agent type, over the simulated agents of every scenario. Pure functions of ``ScenarioArrays`` and
``Rollouts``; ``eval-val`` writes ``OUT/<policy>/diagnose.{json,md}`` from them.
"""

from __future__ import annotations

import math
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from niva.data.scenario import ScenarioArrays
from niva.sim.rollouts import Rollouts

TYPE_NAMES = {0: "unset", 1: "vehicle", 2: "pedestrian", 3: "cyclist", 4: "other"}
STATIONARY_SPEED = 0.3  # m/s: the fastest a "stationary" agent's history may move (tracker jitter is ~0.1 m/s)
STAYS_PUT = 0.5  # m: the farthest a logged agent that "stays put" moves from its position at "now"
STALLED = 0.5  # m/s: a rollout slower than this at the log's last step has stalled ...
STILL_MOVING = 2.0  # m/s: ... where the log is faster than this (a rule's or the model's stop the log does not make)
DT = 0.1


def _heading_steps(heading: np.ndarray) -> np.ndarray:
    """Signed heading change of each step along the last axis, wrapped to [-pi, pi)."""
    return (np.diff(heading, axis=-1) + math.pi) % (2 * math.pi) - math.pi


def _unwrap_turn(heading: np.ndarray) -> np.ndarray:
    """Total signed heading change along the last axis (unwrapped)."""
    return _heading_steps(heading).sum(-1)


def agent_rows(arrays: ScenarioArrays, rollouts: Rollouts) -> list[dict[str, Any]]:
    """One row per simulated agent: type, whether it is stationary in the history and stays put in the log, and
    its rollouts' displacement errors, final displacement from "now", speeds and turning against the log's."""
    tr = arrays.tracks
    now = arrays.current_time_index
    index = {int(o): i for i, o in enumerate(tr.object_id)}
    traj = np.asarray(rollouts.trajectory, np.float64)  # [R, N, 80, 4]
    steps = traj.shape[2]
    rows = []
    for j, obj in enumerate(rollouts.object_id):
        i = index.get(int(obj))
        if i is None:
            continue
        hv = tr.valid[i, : now + 1]
        hx, hy = tr.x[i, : now + 1][hv], tr.y[i, : now + 1][hv]
        if len(hx) >= 2:
            hist_speed = float(np.max(np.hypot(np.diff(hx), np.diff(hy))) / DT)
        else:
            hist_speed = float("nan")
        p0 = np.array([tr.x[i, now], tr.y[i, now]], np.float64)
        fv = tr.valid[i, now + 1 : now + 1 + steps]
        log_xy = np.stack([tr.x[i, now + 1 : now + 1 + steps], tr.y[i, now + 1 : now + 1 + steps]], -1)
        log_h = tr.heading[i, now + 1 : now + 1 + steps]
        n_f = int(fv.sum())
        sim_xy = traj[:, j, :, :2]
        sim_h = traj[:, j, :, 3]
        final_disp = np.linalg.norm(sim_xy[:, -1] - p0, axis=-1)  # [R]
        sim_speed = np.linalg.norm(np.diff(np.concatenate([np.broadcast_to(p0, (traj.shape[0], 1, 2)), sim_xy], 1),
                                           axis=1), axis=-1) / DT  # [R, 80]
        # The rollouts' motion figures over the same agents and steps as the log's own (the log's valid steps): a
        # policy that copies the log (log replay, as the official oracle) copies its invalid placeholder states too,
        # and a jump to one is no motion. An agent without a logged future has none of them.
        span = np.concatenate([[True], fv])
        pair = span[1:] & span[:-1]  # step k reached from step k-1 (k = 0: from "now")
        moving = bool(pair.any())
        dh = _heading_steps(np.concatenate([np.full((traj.shape[0], 1), tr.heading[i, now]), sim_h], 1)) * pair
        row: dict[str, Any] = {
            "scenario_id": arrays.scenario_id,
            "object_id": int(obj),
            "type": TYPE_NAMES.get(int(tr.object_type[i]), "other"),
            "is_eval": bool(arrays.is_eval_agent[i]),
            "history_max_speed": hist_speed,
            "stationary_history": bool(np.isfinite(hist_speed) and hist_speed < STATIONARY_SPEED),
            "log_future_steps": n_f,
            "sim_final_displacement": float(final_disp.mean()),
            "sim_mean_speed": float(sim_speed[:, pair].mean()) if moving else float("nan"),
            "sim_turn_abs": float(np.abs(dh.sum(-1)).mean()) if moving else float("nan"),
            # loops and yaw rate over the simulated steps only (the step from "now" is the history's)
            "sim_loop_fraction": float((np.abs(dh[:, 1:].sum(-1)) > math.pi).mean()) if moving else float("nan"),
            "sim_max_yaw_rate": float(np.median(np.abs(dh[:, 1:]).max(-1) / DT)) if moving else float("nan"),
        }
        if n_f:
            err = np.linalg.norm(sim_xy[:, fv] - log_xy[fv][None], axis=-1)  # [R, n_f]
            ade = err.mean(-1)
            log_disp = np.linalg.norm(log_xy[fv] - p0, axis=-1)
            last = int(np.nonzero(fv)[0][-1])
            lv = np.concatenate([[True], fv])
            lxy = np.concatenate([p0[None], log_xy], 0)
            ok = lv[1:] & lv[:-1]
            log_step_speed = np.linalg.norm(np.diff(lxy, axis=0), axis=-1) / DT  # [80]: step k from k-1
            log_speed = log_step_speed[ok]
            moving_at_end = bool(ok[last]) and float(log_step_speed[last]) > STILL_MOVING
            row.update({
                "ade": float(ade.mean()),
                "min_ade": float(ade.min()),
                "fde": float(np.linalg.norm(sim_xy[:, last] - log_xy[last], axis=-1).mean()),
                "log_stays_put": bool(log_disp.max() < STAYS_PUT),
                "log_final_displacement": float(log_disp[-1]),
                "log_mean_speed": float(log_speed.mean()) if len(log_speed) else float("nan"),
                "log_turn_abs": float(abs(_unwrap_turn(np.concatenate([[tr.heading[i, now]], log_h[fv]])))),
                "log_moving_at_end": moving_at_end,
                "sim_stalled_fraction": float((sim_speed[:, last] < STALLED).mean()) if moving_at_end else None,
            })
        rows.append(row)
    return rows


def _mean(rows: Sequence[Mapping[str, Any]], key: str) -> float | None:
    vals = [r[key] for r in rows if key in r and r[key] is not None and np.isfinite(r[key])]
    return float(np.mean(vals)) if vals else None


def summarise(rows: Iterable[Mapping[str, Any]]) -> dict[str, Any]:
    """Per agent type (and ``all``): counts and means of the rows' figures, and the stationary-agent check
    (agents stationary through the history that stay put in the log: their rollouts' mean final displacement)."""
    rows = list(rows)
    groups: dict[str, list[Mapping[str, Any]]] = {"all": rows}
    for r in rows:
        groups.setdefault(r["type"], []).append(r)
    out: dict[str, Any] = {}
    for name, rs in groups.items():
        still = [r for r in rs if r["stationary_history"] and r.get("log_stays_put")]
        out[name] = {
            "agents": len(rs),
            "agents_with_future": sum(1 for r in rs if r["log_future_steps"]),
            "min_ade": _mean(rs, "min_ade"),
            "ade": _mean(rs, "ade"),
            "fde": _mean(rs, "fde"),
            "log_mean_speed": _mean(rs, "log_mean_speed"),
            "sim_mean_speed": _mean(rs, "sim_mean_speed"),
            "log_turn_abs": _mean(rs, "log_turn_abs"),
            "sim_turn_abs": _mean(rs, "sim_turn_abs"),
            "sim_loop_fraction": _mean(rs, "sim_loop_fraction"),
            "sim_max_yaw_rate_median": _mean(rs, "sim_max_yaw_rate"),
            "stalled": _mean(rs, "sim_stalled_fraction"),
            "stationary_agents": len(still),
            "stationary_sim_final_displacement": _mean(still, "sim_final_displacement"),
        }
    return out


def diagnose(scenarios: Iterable[ScenarioArrays], rollouts_by_id: Mapping[str, Rollouts]) -> dict[str, Any]:
    """``summarise`` over every scenario that has rollouts; ``rows`` keeps the per-agent figures."""
    rows: list[dict[str, Any]] = []
    for arr in scenarios:
        ro = rollouts_by_id.get(arr.scenario_id)
        if ro is not None:
            rows.extend(agent_rows(arr, ro))
    return {"by_type": summarise(rows), "rows": rows, "stationary_speed_m_s": STATIONARY_SPEED,
            "stays_put_m": STAYS_PUT}


def diagnose_markdown(doc: Mapping[str, Any], title: str = "") -> str:
    """The per-type table of :func:`diagnose` as Markdown."""
    cols = [("agents", "agents", "{:d}"), ("min_ade", "minADE m", "{:.2f}"), ("ade", "ADE m", "{:.2f}"),
            ("log_mean_speed", "log speed", "{:.2f}"), ("sim_mean_speed", "sim speed", "{:.2f}"),
            ("log_turn_abs", "log abs turn rad", "{:.2f}"), ("sim_turn_abs", "sim abs turn rad", "{:.2f}"),
            ("sim_loop_fraction", "loops", "{:.3f}"), ("stalled", "stalled", "{:.3f}"),
            ("stationary_agents", "stationary", "{:d}"),
            ("stationary_sim_final_displacement", "stationary drift m", "{:.2f}")]
    lines = [f"### {title}" if title else "### Where the rollouts differ from the log, per agent type", "",
             "| type | " + " | ".join(c[1] for c in cols) + " |", "|---|" + "---|" * len(cols)]
    for name, s in doc["by_type"].items():
        cells = ["-" if s[k] is None else fmt.format(s[k]) for k, _, fmt in cols]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += ["", f"stationary: max history speed < {doc['stationary_speed_m_s']} m/s and the log stays within "
              f"{doc['stays_put_m']} m of its position at the current step; drift = the rollouts' mean final "
              "displacement from that position. loops: share of rollouts turning more than pi in total. stalled: "
              f"share of the rollouts slower than {STALLED} m/s at the log's last step, over agents the log has "
              f"faster than {STILL_MOVING} m/s there.", ""]
    return "\n".join(lines)


def diagnose_run(data, rollouts_dir, max_scenarios: int | None = None) -> dict[str, Any]:
    """:func:`diagnose` of a rollout folder (``OUT/rollouts``) against the scenarios of ``data`` (paths/globs)."""
    from niva.data.scenario import scenario_from_proto
    from niva.wosac.rollout_folder import logged_with_rollouts
    from niva.wosac.submission import from_scenario_rollouts

    scenarios, rollouts = [], {}
    for proto, ro in logged_with_rollouts(data, rollouts_dir, max_scenarios):
        scenarios.append(scenario_from_proto(proto))
        rollouts[proto.scenario_id] = from_scenario_rollouts(ro)
    return diagnose(scenarios, rollouts)
