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
    return 0



if __name__ == "__main__":
    raise SystemExit(main())
