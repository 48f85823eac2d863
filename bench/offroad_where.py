"""Where a policy's rollouts leave the road: per agent type, the log's and the rollouts' offroad shares, and for
rollouts off the road where the log is not, the first offroad step, how far off and for how many steps.

    python bench/offroad_where.py reports/eval-val/niva/rollouts [--data data/synth/validation/*.tfrecord-*] [--max 64]

The official feature (``niva.wosac.fast``'s exact port of ``distance_to_road_edge``): a box is off the road at a
step where its distance to the road edge is > 0. What found the road-keeping rule's 5 cm ratchet (README "NIVA as
a simulator").
"""

from __future__ import annotations

import collections
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402


def main() -> int:
    from bench.where_common import parse_where_args, scenario_batches
    from niva.wosac.diagnose import TYPE_NAMES
    from niva.wosac.fast.scoring import compute_features

    args = parse_where_args(__doc__)
    stats: dict[str, dict[str, list]] = collections.defaultdict(lambda: collections.defaultdict(list))
    for _, _, batch in scenario_batches(args):
        f = compute_features(batch)
        dist, valid = f.distance_to_road_edge[0], f.valid[0]  # [samples (0 = log), evaluated, 80]
        off = (dist > 0) & valid
        for e in range(int(batch.eval_mask[0].sum())):
            s = stats[TYPE_NAMES.get(int(batch.eval_type[0, e]), "other")]
            log_off = bool(off[0, e].any())
            sim_off = off[1:, e].any(-1).numpy()
            s["log"].append(log_off)
            s["sim"].append(sim_off.mean())
            if log_off:
                continue
            s["sim_where_log_on"].append(sim_off.mean())
            for r in np.nonzero(sim_off)[0]:
                steps = off[1 + r, e].numpy()
                s["first"].append(int(np.argmax(steps)))
                s["max_m"].append(float(dist[1 + r, e][valid[1 + r, e]].max()))
                s["share_off"].append(float(steps.mean()))
    for kind, s in sorted(stats.items()):
        where_on = np.mean(s["sim_where_log_on"]) if s["sim_where_log_on"] else 0.0
        print(f"{kind:10s} agents {len(s['log']):4d}  log off {np.mean(s['log']):.3f}  "
              f"rollouts off {np.mean(s['sim']):.3f}  rollouts off where the log is on {where_on:.3f}")
        if s["first"]:
            print(f"           first offroad step p10/50/90 {np.percentile(s['first'], [10, 50, 90])}, "
                  f"furthest off m p10/50/90 {np.percentile(s['max_m'], [10, 50, 90]).round(2)}, "
                  f"median share of steps off {np.median(s['share_off']):.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
