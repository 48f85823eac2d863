"""Where minADE comes from: along-track (speed, timing) against cross-track (path, route) error, per agent type.

    python bench/ade_where.py reports/eval-val/niva/rollouts [--data data/synth/validation/*.tfrecord-*] [--max 64]

Read from the rollouts alone. The official minADE is *joint*: per scenario, the rollout whose mean ADE over the
evaluated agents is lowest. Per evaluated agent this splits the error of that rollout (and of the agent's own best
rollout, the per-agent bound) at each of the log's valid future steps into the component along the logged heading
(ahead of or behind the log: speed and timing) and across it (beside the log: lane, route, drift), reports their
mean absolute sizes per agent type and, for vehicles, per logged manoeuvre (straight against turning, more than
0.5 rad of total heading change) and per logged mean speed; and how far the joint best rollout is from the
per-agent best (what a scenario-level choice costs). Why: a minADE target is missed for different reasons if the
rollouts take the wrong exits than if they take the right ones at the wrong speed.

Calibration of the along-track spread (vehicles with >= 40 valid future steps): the rank of the log's end
position along its heading at "now" among the rollouts' (``along_rank``: 0 = behind every rollout, 1 = beyond
every one). Rollouts drawn from the right distribution put the log beyond all R of them for 1/(R+1) of the agents
and behind all for as many; a U-shaped histogram says the rollouts are too narrow, a lopsided one that they are
too slow or too fast (also printed: the median rollout's end minus the log's, m, per speed at "now" - binned by
what is known when the rollouts start: binned by the log's own future speed, a calibrated model would look too slow
for the agents that sped up and too fast for those that stopped).

Speed over time, by the same bins of the speed at "now": the log's mean speed and the rollouts' at 1, 2, 4, 6 and 8 s
(``speed_at``), so a rollout set that loses speed shows where it does.

ADEs here are means over the log's valid *future* steps; the official ADE averages over all 91 steps, the history's
zero error included, so its numbers are about 80/91 of these.
"""

from __future__ import annotations

import collections
import math
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402

T0 = 11  # first simulated step of the 91


def errors(xyzh: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(ade [R, E], along [R, E], cross [R, E])`` of rollouts 1.. against the log (row 0) over the log's valid
    future steps: the mean displacement and the mean absolute components along and across the logged heading.
    ``xyzh`` [1+R, E, 91, 4], ``valid`` [E, 91] (the log's)."""
    log, sim = xyzh[0, :, T0:], xyzh[1:, :, T0:]
    ok = valid[:, T0:].to(sim.dtype)  # [E, 80]
    d = sim[..., :2] - log[None, ..., :2]
    c, s = torch.cos(log[..., 3]), torch.sin(log[..., 3])
    along = d[..., 0] * c + d[..., 1] * s
    cross = -d[..., 0] * s + d[..., 1] * c
    n = ok.sum(-1).clamp(min=1.0)
    mean = lambda v: (v * ok).sum(-1) / n  # noqa: E731
    return mean(d.norm(dim=-1)), mean(along.abs()), mean(cross.abs())


CALIBRATION_MIN_STEPS = 40  # valid future steps an agent needs for the calibration reading


def along_rank(xyzh: torch.Tensor, valid: torch.Tensor, e: int) -> tuple[float, float, float] | None:
    """``(rank, median offset m, speed now m/s)`` of agent ``e``'s log at its last valid future step, along
    its logged heading at the last history step: the share of rollouts ending behind the log (ties half), the
    median rollout's end minus the log's, and the log's speed over the last history step; None with fewer than
    :data:`CALIBRATION_MIN_STEPS` valid future steps. ``xyzh`` [1+R, E, 91, 4] (row 0 the log), ``valid`` [E, 91]."""
    idx = torch.nonzero(valid[e, T0:]).flatten()
    if len(idx) < CALIBRATION_MIN_STEPS or not bool(valid[e, T0 - 1] & valid[e, T0 - 2]):
        return None
    t = int(idx[-1]) + T0
    p0 = xyzh[0, e, T0 - 1]
    c, s = torch.cos(p0[3]), torch.sin(p0[3])
    ahead = (xyzh[:, e, t, 0] - p0[0]) * c + (xyzh[:, e, t, 1] - p0[1]) * s  # [1+R]
    log, sim = float(ahead[0]), ahead[1:]
    rank = float((sim < log).double().mean() + 0.5 * (sim == log).double().mean())
    speed_now = float((xyzh[0, e, T0 - 1, :2] - xyzh[0, e, T0 - 2, :2]).norm()) / 0.1
    return rank, float(sim.quantile(0.5)) - log, speed_now


PROFILE_STEPS = (10, 20, 40, 60, 80)  # future steps (1, 2, 4, 6, 8 s) of the speed profile


def speed_at(xyzh: torch.Tensor, valid: torch.Tensor, e: int) -> list[tuple[float, float] | None]:
    """Agent ``e``'s (log speed, mean rollout speed) m/s at each of :data:`PROFILE_STEPS` (None where the log is
    not valid at that step and the one before). ``xyzh`` [1+R, E, 91, 4], ``valid`` [E, 91]."""
    out = []
    for k in PROFILE_STEPS:
        t = T0 - 1 + k
        if t >= xyzh.shape[2] or not bool(valid[e, t] & valid[e, t - 1]):
            out.append(None)
            continue
        speed = (xyzh[:, e, t, :2] - xyzh[:, e, t - 1, :2]).norm(dim=-1) / 0.1  # [1+R]
        out.append((float(speed[0]), float(speed[1:].mean())))
    return out


def total_turn(heading: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """|heading change| between the first and the last valid future step of each agent [E], rad."""
    out = torch.zeros(heading.shape[0], dtype=heading.dtype)
    for e in range(heading.shape[0]):
        idx = torch.nonzero(valid[e, T0 - 1:]).flatten() + T0 - 1
        if len(idx) >= 2:
            out[e] = abs(math.remainder(float(heading[e, idx[-1]] - heading[e, idx[0]]), 2 * math.pi))
    return out


def main() -> int:
    from bench.where_common import parse_where_args, scenario_batches
    from niva.sim.control_stats import spearman
    from niva.wosac.diagnose import TYPE_NAMES

    args = parse_where_args(__doc__)
    rows: dict[str, list] = collections.defaultdict(list)  # per type: (joint ade, along, cross, own-best ...)
    vehicles = []  # (turn, log speed, joint ade, joint along, joint cross, own best ade)
    scenes = []  # (agents, joint minADE, mean of per-agent minADE)
    calibration = []  # vehicles: (rank, median offset, speed now)
    profiles = []  # vehicles, as calibration: speed_at
    n_rollouts = 0
    for _, prepared, b in scenario_batches(args):
        E = prepared.n_eval
        xyzh = b.xyzh[0, :, :E].double()  # evaluated agents first
        valid = b.valid[0, 0, :E] & b.eval_mask[0][:, None]
        ade, along, cross = errors(xyzh, valid)  # [R, E]
        has = valid[:, T0:].any(-1)
        if not bool(has.any()):
            continue
        joint = int(ade[:, has].mean(-1).argmin())
        own = ade.argmin(0)  # [E]
        scenes.append((int(has.sum()), float(ade[joint, has].mean()), float(ade.amin(0)[has].mean())))
        turn = total_turn(xyzh[0, :, :, 3], valid)
        step = (xyzh[0, :, T0:, :2] - xyzh[0, :, T0 - 1:-1, :2]).norm(dim=-1) / 0.1
        ok = valid[:, T0:] & valid[:, T0 - 1:-1]
        log_speed = (step * ok).sum(-1) / ok.sum(-1).clamp(min=1)
        for e in torch.nonzero(has).flatten().tolist():
            kind = TYPE_NAMES.get(int(b.eval_type[0, e]), "other")
            o = int(own[e])
            rec = (float(ade[joint, e]), float(along[joint, e]), float(cross[joint, e]),
                   float(ade[o, e]), float(along[o, e]), float(cross[o, e]))
            rows[kind].append(rec)
            if kind == "vehicle":
                vehicles.append((float(turn[e]), float(log_speed[e])) + rec)
                cal = along_rank(xyzh, valid, e)
                if cal is not None:
                    calibration.append(cal)
                    profiles.append(speed_at(xyzh, valid, e))
                    n_rollouts = xyzh.shape[0] - 1
    if not scenes:
        print("no scenario of the data has a rollout file there")
        return 1
    sc = np.array(scenes)
    print(f"{len(sc)} scenarios: joint minADE {sc[:, 1].mean():.2f} m, mean of the per-agent minADE "
          f"{sc[:, 2].mean():.2f} m (the joint choice costs {sc[:, 1].mean() - sc[:, 2].mean():.2f} m); "
          f"Spearman(agents, joint minADE) {spearman(sc[:, 0], sc[:, 1]):.2f} (future steps only; the official "
          f"minADE averages over all 91 steps: about {sc[:, 1].mean() * 80 / 91:.2f})")
    print("type        agents | joint best rollout: ADE  along  cross | the agent's own best: ADE  along  cross")
    for kind in ("vehicle", "cyclist", "pedestrian"):
        r = np.array(rows.get(kind, []))
        if len(r):
            m = r.mean(0)
            print(f"{kind:11s} {len(r):6d} | {m[0]:26.2f} {m[1]:6.2f} {m[2]:6.2f} | {m[3]:22.2f} {m[4]:6.2f} "
                  f"{m[5]:6.2f}")
    v = np.array(vehicles)
    if len(v):
        print("vehicles by logged manoeuvre and speed (joint best rollout: ADE, along, cross; own best ADE):")
        groups = {"straight (turn < 0.5 rad)": v[:, 0] < 0.5, "turning (>= 0.5 rad)": v[:, 0] >= 0.5}
        for lo, hi in ((0, 2), (2, 6), (6, 10), (10, 99)):
            groups[f"log speed {lo}-{hi} m/s"] = (v[:, 1] >= lo) & (v[:, 1] < hi)
        for name, m in groups.items():
            if m.any():
                g = v[m].mean(0)
                print(f"  {name:26s} n {int(m.sum()):4d}  ADE {g[2]:5.2f}  along {g[3]:5.2f}  cross {g[4]:5.2f}  "
                      f"own best {g[5]:5.2f}")
    if calibration:
        c = np.array(calibration)
        hist = np.histogram(c[:, 0], bins=10, range=(0.0, 1.0))[0] / len(c)
        print(f"calibration of the along-track spread, {len(c)} vehicles (log's end rank among {n_rollouts} "
              f"rollouts; calibrated: {1 / (n_rollouts + 1):.3f} beyond all and behind all)")
        print(f"  log beyond every rollout {np.mean(c[:, 0] >= 1.0):.3f}, behind every rollout "
              f"{np.mean(c[:, 0] <= 0.0):.3f}; rank histogram (10 bins) {' '.join(f'{h:.2f}' for h in hist)}")
        for lo, hi in ((-99, 0.5), (0.5, 3), (3, 7), (7, 99)):
            m = (c[:, 2] >= lo) & (c[:, 2] < hi)
            if m.any():
                name = f"speed now {max(lo, 0)}-{hi} m/s" if hi < 99 else f"speed now >= {lo} m/s"
                print(f"  {name:26s} n {int(m.sum()):4d}  median rollout - log {np.mean(c[m, 1]):+6.2f} m  beyond "
                      f"all {np.mean(c[m, 0] >= 1.0):.3f}  behind all {np.mean(c[m, 0] <= 0.0):.3f}")
                cells = []
                for k, step in enumerate(PROFILE_STEPS):
                    vals = [profiles[i][k] for i in np.flatnonzero(m) if profiles[i][k] is not None]
                    if vals:
                        v = np.array(vals)
                        cells.append(f"{step / 10:.0f} s {v[:, 0].mean():.1f}/{v[:, 1].mean():.1f}")
                print(f"  {'':26s} speed log/rollouts m/s: {'  '.join(cells)}")
    return 0



if __name__ == "__main__":
    raise SystemExit(main())
