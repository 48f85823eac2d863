"""Where the safety gap holds vehicles back: per held step, who the leader is; per rollout, what it costs in speed.

    python bench/gap_where.py reports/eval-val/niva/rollouts [--data data/synth/validation/*.tfrecord-*] [--max 64]

Read from the rollouts alone (no sampler instrumentation): a kinematic agent (vehicle, cyclist) is *held* at a
step where the nearest agent ahead in its corridor (``niva.data.features.nearest_leader``, the rule's own test)
sits at the rule's bumper gap (``--gap`` +- 0.15 m). Held steps are split by the leader's relative heading (same
way, oncoming, crossing), whether it stands (< 0.5 m/s), whether the two hold each other (a deadlock: each is the
other's leader) and whether the follower in the log had a leader within 5 m at that step too (a queue the log
also has). Per vehicle rollout the mean speed over the log's valid future steps is set against the log's, split by
rollouts that were ever held and those that never were: what minADE pays for the rule. A vehicle that stands at
the end where the log still drives is put down to a leader at the gap, a road edge, a stop line ahead (red or green
in the log at that step), or none of these (the model stops by itself); so is the first step at which it fell below
that speed (if it moved at the start), where the leader is also split by its relative heading and whether it drives
in the log then (a queue behind a stop that only the rollout has): the end says where vehicles stand, the first stop
why they began to. After that first stop: whether the rollout ever drives again (faster than 2 m/s), and for those that
never do, whether the way ahead was free (no agent within 10 m in the corridor) on most of the remaining steps - a
car that stands for good on a free road is the model's own standstill, not a rule's.
"""

from __future__ import annotations

import collections
import math
import sys
from pathlib import Path
from typing import NamedTuple

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402

T0 = 11  # first simulated step of the 91


def _speed(xyzh: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-step speed m/s [..., 91] (step t from t-1) and its validity."""
    d = (xyzh[..., 1:, :2] - xyzh[..., :-1, :2]).norm(dim=-1) / 0.1
    ok = valid[..., 1:] & valid[..., :-1]
    z = torch.zeros_like(d[..., :1])
    return torch.cat([z, d], -1), torch.cat([torch.zeros_like(ok[..., :1]), ok], -1)


def _at_stop_line(pose: torch.Tensor, signals, t: int) -> str | None:
    """Whether a vehicle at ``pose`` (x, y, z, heading) stands before a stop line (0-25 m ahead, within 2.5 m to
    the side): "before a red light" if its lane's logged state at step ``t`` is a stop state, "before a green
    light" otherwise (stopped where the light lets it go); None if no stop line is there."""
    from niva.data.features import RED_STATES

    x, y, h = float(pose[0]), float(pose[1]), float(pose[3])
    c, s = math.cos(h), math.sin(h)
    found = None
    for j in range(signals.num_lanes):
        sp = signals.stop_point[j]
        if not np.isfinite(sp).all():
            continue
        lx = c * (sp[0] - x) + s * (sp[1] - y)
        ly = -s * (sp[0] - x) + c * (sp[1] - y)
        if 0.0 < lx < 25.0 and abs(ly) < 2.5:
            if int(signals.state[min(t, signals.state.shape[0] - 1), j]) in RED_STATES:
                return "before a red light"
            found = "before a green light"
    return found


def _relation(heading: torch.Tensor, m: int, n: int, t: int) -> str:
    """Agent ``m``'s heading against agent ``n``'s at step ``t`` (``heading`` [N, 91]): same / oncoming / crossing."""
    dh = abs(math.remainder(float(heading[m, t] - heading[n, t]), 2 * math.pi))
    return "same" if dh < math.pi / 4 else "oncoming" if dh > 3 * math.pi / 4 else "crossing"


class _Scene(NamedTuple):
    """One scenario's rollouts as :func:`main` reads them (rollout 0 is the log)."""

    has: torch.Tensor  # [A, 91, N] a leader in the corridor
    gap: torch.Tensor  # [A, 91, N] its bumper gap, m
    leader: torch.Tensor  # [A, 91, N] its index
    valid: torch.Tensor  # [A, N, 91]
    speed: torch.Tensor  # [A, N, 91] m/s
    edge: torch.Tensor  # [A, evaluated, 80] signed distance to the road edge (> 0: off the road)
    pose: torch.Tensor  # [A, N, 91, 4]
    signals: object  # niva.data.scenario signals (stop points, logged states)
    rule_gap: float  # the safety gap, m


def _stop_cause(s: _Scene, a: int, n: int, t: int, split_leader: bool) -> str:
    """Why vehicle ``n`` of rollout ``a`` stands at step ``t``: a leader at the gap (``split_leader``: with its
    relative heading and whether it drives in the log then), a road edge within 0.3 m, a stop line ahead (red or
    green in the log at ``t``), or none of these (the model)."""
    from niva.wosac.diagnose import STILL_MOVING

    if bool(s.has[a, t, n]) and float(s.gap[a, t, n]) < s.rule_gap + 0.5:
        if not split_leader:
            return "behind a leader"
        m = int(s.leader[a, t, n])
        drives = bool(s.valid[0, m, t]) and float(s.speed[0, m, t]) > STILL_MOVING
        rel = _relation(s.pose[a, ..., 3], m, n, t)
        return f"behind a leader ({rel}, {'drives' if drives else 'stands'} in the log)"
    if float(s.edge[a, n, t - T0]) > -0.3:
        return "at a road edge"
    return _at_stop_line(s.pose[a, n, t], s.signals, t) or "neither"


RESTART_SPEED = 2.0  # m/s: a stopped vehicle "drives again" above this
FREE_AHEAD = 10.0  # m: no agent this close ahead in the corridor = the way ahead is free


def after_first_stop(speed: torch.Tensor, ok: torch.Tensor, has: torch.Tensor, gap: torch.Tensor, t: int
                     ) -> tuple[bool, float | None]:
    """A rollout's fate after its first stop at step ``t`` (``speed`` [91] m/s, ``ok`` [91] valid, ``has`` / ``gap``
    [91] its leader): ``(restarted, free_share)`` - whether it drives faster than :data:`RESTART_SPEED` at a later
    valid step, and if it never does the share of its later valid steps with no leader within :data:`FREE_AHEAD`
    (None when no valid step follows)."""
    later = [u for u in range(t + 1, speed.shape[-1]) if bool(ok[u])]
    if any(float(speed[u]) > RESTART_SPEED for u in later):
        return True, None
    if not later:
        return False, None
    free = [not (bool(has[u]) and float(gap[u]) < FREE_AHEAD) for u in later]
    return False, sum(free) / len(free)


def main() -> int:
    from bench.where_common import parse_where_args, scenario_batches
    from niva.data.features import nearest_leader
    from niva.data.scenario import scenario_from_proto
    from niva.wosac.diagnose import STALLED, STILL_MOVING, TYPE_NAMES
    from niva.wosac.fast.scoring import compute_features

    args = parse_where_args(__doc__, lambda ap: ap.add_argument("--gap", type=float, default=2.0,
                                                                help="the rule's bumper gap, m"))
    held = collections.Counter()
    stuck_why = collections.Counter()
    first_why = collections.Counter()  # the same at the first step below STALLED, for the rollouts that moved then
    rollouts: dict[str, list] = collections.defaultdict(list)  # (log speed, sim speed, ever held, stuck at end)
    fates: list[tuple[bool, float | None]] = []  # after_first_stop of each first stop where the log drives
    for scenario, prepared, b in scenario_batches(args):
        type_of = {t.id: t.object_type for t in scenario.tracks}
        kinds = torch.tensor([type_of[int(i)] for i in prepared.object_id])  # evaluated objects first
        pose = b.xyzh[0].double()  # [A, N, 91, 4]: x, y, z, heading
        valid = b.valid[0] & b.object_mask[0][None, :, None]
        A, N = pose.shape[:2]
        size = b.lwh[0][:, T0 - 1].double()[None].expand(A, N, 3)  # length, width, height at the current step
        has, gap, j = nearest_leader(pose, valid, size)  # [A, 91, N]
        speed, sok = _speed(pose, valid)  # [A, N, 91]
        n_eval = prepared.n_eval
        edge = compute_features(b).distance_to_road_edge[0]  # [A, evaluated, 80] (> 0: off the road)
        heading = pose[..., 3]  # [A, N, 91]
        signals = scenario_from_proto(scenario).signals
        scene = _Scene(has, gap, j, valid, speed, edge, pose, signals, args.gap)
        for a in range(1, A):
            for n in range(N):
                if int(kinds[n]) not in (1, 3):
                    continue
                ever = False
                for t in range(T0, 91):
                    if not (bool(valid[a, n, t]) and bool(has[a, t, n])):
                        continue
                    g = float(gap[a, t, n])
                    if abs(g - args.gap) > 0.15:
                        continue
                    ever = True
                    m = int(j[a, t, n])
                    rel = _relation(heading[a], m, n, t)
                    stands = "stands" if float(speed[a, m, t]) < 0.5 else "moves"
                    mutual = bool(has[a, t, m]) and int(j[a, t, m]) == n
                    log_queue = bool(valid[0, n, t]) and bool(has[0, t, n]) and float(gap[0, t, n]) < 5.0
                    lead_kind = TYPE_NAMES.get(int(kinds[m]), "other")
                    held[("all",)] += 1
                    held[("rel", rel, stands)] += 1
                    held[("leader", lead_kind)] += 1
                    held[("mutual", mutual)] += 1
                    held[("log queues too", log_queue)] += 1
                if int(kinds[n]) != 1 or n >= n_eval:
                    continue
                lv = sok[0, n, T0:] & valid[0, n, T0:]
                sv = lv & sok[a, n, T0:]
                if int(sv.sum()) < 5:
                    continue
                both = torch.cat([torch.zeros(T0, dtype=torch.bool), sv])  # [91]
                stops = [t for t in range(T0, 91) if bool(both[t]) and float(speed[a, n, t]) < STALLED
                         and float(speed[0, n, t]) > STILL_MOVING and float(speed[a, n, t - 1]) >= STALLED]
                if stops:
                    fates.append(after_first_stop(speed[a, n], both, has[a, :, n], gap[a, :, n], stops[0]))
                log_v = float(speed[0, n, T0:][sv].mean())
                sim_v = float(speed[a, n, T0:][sv].mean())
                last = int(torch.nonzero(sv)[-1]) + T0
                stuck = float(speed[a, n, last]) < STALLED and float(speed[0, n, last]) > STILL_MOVING
                rollouts["vehicle"].append((log_v, sim_v, ever, stuck))
                if not stuck:
                    continue
                stuck_why[_stop_cause(scene, a, n, last, split_leader=False)] += 1
                if float(speed[a, n, T0 - 1]) >= STALLED:
                    first = next(t for t in range(T0, last + 1) if bool(sv[t - T0]) and float(speed[a, n, t]) < STALLED)
                    first_why[_stop_cause(scene, a, n, first, split_leader=True)] += 1
    total = held[("all",)]
    print(f"held steps (kinematic agents at the {args.gap} m gap): {total}")
    for key in sorted(k for k in held if k != ("all",)):
        print(f"  {' / '.join(map(str, key)):32s} {held[key] / max(total, 1):.3f}")
    r = np.array(rollouts["vehicle"], dtype=float)
    if len(r):
        log_v, sim_v, ever, stuck = r.T
        ever, stuck = ever.astype(bool), stuck.astype(bool)
        deficit = log_v - sim_v
        print(f"vehicle rollouts {len(r)}: log {log_v.mean():.2f} m/s, sim {sim_v.mean():.2f} m/s "
              f"(deficit {deficit.mean():.2f})")
        for name, m in (("ever held", ever), ("never held", ~ever)):
            print(f"  {name:10s} share {m.mean():.3f}  log {log_v[m].mean():.2f}  sim {sim_v[m].mean():.2f}  "
                  f"deficit {deficit[m].mean():.2f}  share of the total deficit "
                  f"{deficit[m].sum() / max(deficit.sum(), 1e-9):.2f}")
        print(f"  stuck at the end (sim < {STALLED} m/s where the log > {STILL_MOVING}): {stuck.mean():.3f} of the "
              f"rollouts, "
              f"{ever[stuck].mean() if stuck.any() else 0:.2f} of them ever held; at the end "
              + ", ".join(f"{w} {c / max(sum(stuck_why.values()), 1):.2f}" for w, c in stuck_why.most_common()))
        print(f"  where the {sum(first_why.values())} of them that moved at the start first fell below {STALLED} m/s: "
              + ", ".join(f"{w} {c / max(sum(first_why.values()), 1):.2f}" for w, c in first_why.most_common()))
    if fates:
        never = [f for r, f in fates if not r and f is not None]
        print(f"vehicle rollouts that fall below {STALLED} m/s where the log drives faster than {STILL_MOVING}: "
              f"{len(fates)}; drive again (> {RESTART_SPEED} m/s): {np.mean([r for r, _ in fates]):.3f}; of the "
              f"{len(never)} that never do, the way ahead free (no agent within {FREE_AHEAD:.0f} m) on >= 90 % of "
              f"the remaining steps: {np.mean([f >= 0.9 for f in never]) if never else 0:.3f}, on none: "
              f"{np.mean([f == 0 for f in never]) if never else 0:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
