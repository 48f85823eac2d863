"""Physical plausibility and latent signal of the synthetic data set, measured with the OFFICIAL Waymo features.

The logged (ground-truth) trajectories of each validation scenario are fed to the official
``metric_features.compute_metric_features`` as if they were a rollout (``converters.scenario_to_joint_scene`` +
``use_log_validity=True``, exactly how ``compute_scenario_rollouts_features`` builds its log features), once for the
official evaluated agents (SDC + tracks_to_predict) and once with every sim agent evaluated. Reported: collision,
offroad (vehicles and cyclists; pedestrians walk on sidewalks, which are off-road by definition) and red-light
rates; the share of kinematic samples inside the official histogram ranges; Spearman(style, mean free-flow speed);
and whether different intentions from the same entry lane end in different places.

    .venv/bin/python bench/synth_plausibility.py                 # default validation split (seed 0, 64 scenarios)
    .venv/bin/python bench/synth_plausibility.py --data data/synth  # read the shards written by `niva synth`

Writes reports/bench/synth_plausibility.json and prints a table.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

TARGETS = {"collision_rate": 0.02, "offroad_rate": 0.02, "red_light_rate": 0.01}
RANGES = {  # the official config's histogram ranges (challenge_2024_config.textproto)
    "linear_speed": (0.0, 25.0),
    "linear_acceleration": (-12.0, 12.0),
    "angular_speed": (-0.628, 0.628),
    "angular_acceleration": (-3.14, 3.14),
}


def _features(scenario_bytes: bytes, all_agents: bool, all_red: bool = False):
    import tensorflow as tf  # noqa: F401  (lazy: only the worker processes pay for TensorFlow)
    from waymo_open_dataset.protos import scenario_pb2
    from waymo_open_dataset.utils.sim_agents import converters, submission_specs
    from waymo_open_dataset.wdl_limited.sim_agents_metrics import metric_features

    ct = submission_specs.ChallengeType.SIM_AGENTS
    sc = scenario_pb2.Scenario.FromString(scenario_bytes)
    if all_agents:
        del sc.tracks_to_predict[:]
        for i, tr in enumerate(sc.tracks):
            if tr.states[10].valid and i != sc.sdc_track_index:
                sc.tracks_to_predict.add(track_index=i)
    if all_red:  # negative control: every signal STOP, so each stop-line crossing must count as a violation
        for dms in sc.dynamic_map_states:
            for ls in dms.lane_states:
                ls.state = 4
    joint = converters.scenario_to_joint_scene(sc, ct)
    f = metric_features.compute_metric_features(sc, joint, ct, use_log_validity=True)
    valid = f.valid.numpy()[0]
    out = {
        "object_type": f.object_type.numpy()[0].tolist(),
        "collision": (f.collision_per_step.numpy()[0] & valid).any(axis=1).tolist(),
        "offroad": (f.offroad_per_step.numpy()[0] & valid).any(axis=1).tolist(),
        "red_light": (f.traffic_light_violation_per_step.numpy()[0] & valid).any(axis=1).tolist(),
    }
    for name in RANGES:
        x = getattr(f, name).numpy()[0]
        lo, hi = RANGES[name]
        m = valid & np.isfinite(x)
        # the official masks: speed needs i-1, i+1; acceleration needs i-2..i+2 (ends are padded invalid)
        inside = (x >= lo) & (x <= hi)
        out[name] = [int((inside & m).sum()), int(m.sum())]
    return out


def _both(scenario_bytes: bytes):
    return _features(scenario_bytes, False), _features(scenario_bytes, True)


def _all_red(scenario_bytes: bytes):
    return _features(scenario_bytes, True, all_red=True)


def _signalised(blob: bytes) -> bool:
    from waymo_open_dataset.protos import scenario_pb2
    return any(len(d.lane_states) for d in scenario_pb2.Scenario.FromString(blob).dynamic_map_states)


def time_official_rollouts(scenario_bytes: bytes, n_rollouts: int = 32) -> float:
    """Seconds for the official compute_scenario_rollouts_features on the log replayed ``n_rollouts`` times."""
    from waymo_open_dataset.protos import scenario_pb2, sim_agents_submission_pb2
    from waymo_open_dataset.utils.sim_agents import converters, submission_specs
    from waymo_open_dataset.wdl_limited.sim_agents_metrics import metric_features

    ct = submission_specs.ChallengeType.SIM_AGENTS
    sc = scenario_pb2.Scenario.FromString(scenario_bytes)
    joint = converters.scenario_to_joint_scene(sc, ct)
    rollouts = sim_agents_submission_pb2.ScenarioRollouts(scenario_id=sc.scenario_id,
                                                          joint_scenes=[joint] * n_rollouts)
    t0 = time.perf_counter()
    metric_features.compute_scenario_rollouts_features(sc, rollouts, ct)
    return time.perf_counter() - t0


def _load(args) -> tuple[list[bytes], list[dict]]:
    if args.data:
        import pandas as pd

        from niva.data.tfrecord import iter_records
        files = sorted(Path(args.data, "validation").glob("validation.tfrecord-*"))
        if not files:
            raise SystemExit(f"{args.data}/validation: no validation.tfrecord-* shards")
        blobs = [b for f in files for b in iter_records(f)][: args.num or None]
        rows = pd.read_parquet(Path(args.data, "latents", "validation.parquet")).to_dict("records")
        return blobs, rows
    from niva.data.synth.writer import PROFILES, scenario_payload
    blobs, rows = [], []
    n = args.num or PROFILES["default"]["validation"]
    for i in range(n):
        full, _hist, r = scenario_payload(args.seed, "validation", i, PROFILES["default"]["options"])
        blobs.append(full)
        rows.extend(r)
    return blobs, rows


def latent_checks(blobs: list[bytes], rows: list[dict]) -> dict:
    """Style -> free-flow speed correlation, and intention -> end-point separation (from the protos + latents)."""
    from waymo_open_dataset.protos import scenario_pb2

    from niva.sim.control_stats import spearman
    lat = {(r["scenario_id"], r["object_id"]): r for r in rows}
    styles, speeds, ratios = [], [], []
    ends: dict[tuple, list] = {}
    for b in blobs:
        sc = scenario_pb2.Scenario.FromString(b)
        xy = {tr.id: np.array([[s.center_x, s.center_y, s.velocity_x, s.velocity_y, s.valid] for s in tr.states])
              for tr in sc.tracks}
        all_xy = np.stack([xy[tr.id] for tr in sc.tracks])  # [N, T, 5]
        for tr in sc.tracks:
            r = lat.get((sc.scenario_id, tr.id))
            if r is None or r["agent_type"] != "vehicle":
                continue
            a = xy[tr.id]
            val = a[:, 4] > 0
            if val.sum() < 30:
                continue
            # free flow: cruising (|acceleration| < 0.5 m/s^2, speed > 2 m/s) with no other agent within 40 m
            # ahead in a +-30 degree cone
            sp = np.hypot(a[:, 2], a[:, 3])
            acc = np.full(len(a), np.inf)
            both = val[2:] & val[:-2]
            acc[1:-1] = np.where(both, (sp[2:] - sp[:-2]) / 0.2, np.inf)
            free = np.zeros(len(a), dtype=bool)
            for t in np.nonzero(val)[0]:
                if sp[t] < 2.0 or abs(acc[t]) > 0.5:
                    continue
                hd = a[t, 2:4] / sp[t]
                d = all_xy[:, t, :2] - a[t, :2]
                ok = all_xy[:, t, 4] > 0
                dist = np.linalg.norm(d, axis=1)
                ahead = (d @ hd) > 0
                cone = (d @ hd) > np.cos(np.radians(30)) * dist
                blocked = ok & ahead & cone & (dist < 40) & (dist > 0.1)
                free[t] = not blocked.any()
            free &= val
            if r["intention"] == "stop" or free.sum() < 20:
                continue
            styles.append(r["style"])
            speeds.append(float(sp[free].mean()))
            ratios.append(float(sp[free].mean() / r["speed_limit"]))
        # where each vehicle ends: the lane nearest its last valid position (a connector counts as its exit lane)
        from scipy.spatial import cKDTree
        pts, owner, exit_of = [], [], {}
        for f in sc.map_features:
            if f.HasField("lane"):
                p = np.array([[q.x, q.y] for q in f.lane.polyline])
                pts.append(p)
                owner.extend([f.id] * len(p))
                if f.lane.interpolating and f.lane.exit_lanes:
                    exit_of[f.id] = f.lane.exit_lanes[0]
        tree = cKDTree(np.concatenate(pts))
        owner = np.array(owner)
        for tr in sc.tracks:
            r = lat.get((sc.scenario_id, tr.id))
            if r is None or r["agent_type"] != "vehicle" or r["intention"] == "stop":
                continue
            a = xy[tr.id]
            val = np.nonzero(a[:, 4] > 0)[0]
            if len(val) < 2:
                continue
            last = owner[tree.query(a[val[-1], :2])[1]]
            last = exit_of.get(int(last), int(last))
            if last == r["entry_lane_id"]:
                continue  # still on its entry lane: the manoeuvre has not happened within the 9 s
            key = (sc.scenario_id, r["entry_lane_id"])
            ends.setdefault(key, []).append((r["intention"], last))
    same_int, diff_int = [], []
    for items in ends.values():
        for i in range(len(items)):
            for j in range(i + 1, len(items)):
                (ia, la), (ib, lb) = items[i], items[j]
                (same_int if ia == ib else diff_int).append(la != lb)
    return {
        "style_speed_spearman": spearman(styles, speeds),
        "style_speed_ratio_spearman": spearman(styles, ratios),
        "free_flow_vehicles": len(styles),
        "end_lane_differs_given_different_intention": float(np.mean(diff_int)) if diff_int else float("nan"),
        "end_lane_differs_given_same_intention": float(np.mean(same_int)) if same_int else float("nan"),
        "pairs_different_intention": len(diff_int),
        "pairs_same_intention": len(same_int),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", help="a `niva synth` output folder (default: generate the default validation split)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--num", type=int, default=0, help="number of scenarios (default: the whole split)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", default=str(ROOT / "reports" / "bench" / "synth_plausibility.json"))
    p.add_argument("--time-rollouts", type=int, default=2, help="scenarios to time the official 32-rollout features on")
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    blobs, rows = _load(args)
    gen_s = time.perf_counter() - t0
    from niva.progress import progress_bar

    with ProcessPoolExecutor(args.workers) as ex:
        res = list(progress_bar(ex.map(_both, blobs), total=len(blobs), desc="official features (log replay)"))
        timings = list(ex.map(time_official_rollouts, blobs[: args.time_rollouts]))
        controls = list(ex.map(_all_red, [b for b in blobs if _signalised(b)][:4]))
    from niva.data.synth import GENERATOR_VERSION
    if args.data:
        man = json.loads(Path(args.data, "manifest.json").read_text())
        source = f"{args.data} (generator {man.get('generator_version')}, seed {man.get('seed')})"
    else:
        source = f"generated: generator {GENERATOR_VERSION}, seed {args.seed}, validation"
    report: dict = {"scenarios": len(blobs), "source": source}
    for name, which in (("evaluated_agents", 0), ("all_sim_agents", 1)):
        feats = [r[which] for r in res]
        typ = np.concatenate([f["object_type"] for f in feats])
        col = np.concatenate([f["collision"] for f in feats])
        off = np.concatenate([f["offroad"] for f in feats])
        red = np.concatenate([f["red_light"] for f in feats])
        road_users = typ != 2
        vehicles = typ == 1
        block = {
            "objects": int(len(typ)),
            "collision_rate": float(col.mean()),
            "offroad_rate": float(off[road_users].mean()),
            "offroad_rate_pedestrians": float(off[typ == 2].mean()) if (typ == 2).any() else float("nan"),
            "red_light_rate": float(red[vehicles].mean()),
        }
        for k in RANGES:
            inside = sum(f[k][0] for f in feats)
            tot = sum(f[k][1] for f in feats)
            block[f"{k}_in_range"] = inside / max(tot, 1)
        report[name] = block
    typ = np.concatenate([c["object_type"] for c in controls]) if controls else np.zeros(0)
    red = np.concatenate([c["red_light"] for c in controls]) if controls else np.zeros(0)
    report["negative_control_all_red_light_rate"] = float(red[typ == 1].mean()) if len(red) else float("nan")
    report["latent"] = latent_checks(blobs, rows)
    report["official_rollout_features_seconds_per_scenario"] = timings
    report["targets"] = TARGETS
    ev = report["evaluated_agents"]
    # Issue 3's latent-signal target is Spearman(style, mean free-flow speed) > 0.6 on raw speed; that is what
    # "pass" checks. The style scales the desired speed relative to the posted limit (which varies 25-45 mph between
    # scenes), so the limit-normalised correlation is reported beside it as "pass_limit_normalised".
    physical_ok = bool(all(ev[k] < v for k, v in TARGETS.items()) and report["negative_control_all_red_light_rate"] > 0)
    report["pass"] = physical_ok and report["latent"]["style_speed_spearman"] > 0.6
    report["pass_limit_normalised"] = physical_ok and report["latent"]["style_speed_ratio_spearman"] > 0.6
    report["elapsed_s"] = time.perf_counter() - t0
    report["generation_s"] = gen_s
    from niva.atomic import atomic_write_text

    atomic_write_text(args.out, json.dumps(report, indent=2))
    print(f"{'check':44s} {'evaluated':>10s} {'all sim':>10s} {'target':>8s}")
    for k in ("collision_rate", "offroad_rate", "red_light_rate", "offroad_rate_pedestrians",
              *[f"{k}_in_range" for k in RANGES]):
        tgt = f"< {TARGETS[k]:.2f}" if k in TARGETS else ""
        print(f"{k:44s} {report['evaluated_agents'][k]:10.4f} {report['all_sim_agents'][k]:10.4f} {tgt:>8s}")
    for k, val in report["latent"].items():
        print(f"{k:44s} {val:10.4f}" if isinstance(val, float) else f"{k:44s} {val:10d}")
    print(f"negative control (all lights red): red-light rate {report['negative_control_all_red_light_rate']:.3f}"
          " (must be > 0: the feature sees this data's stop-line crossings)")
    print(f"official 32-rollout features, s/scenario: {', '.join(f'{t:.2f}' for t in timings)}")
    print(f"source: {report['source']}")
    print(f"wrote {args.out}  pass={report['pass']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
