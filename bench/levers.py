"""NIVA lever study: each variant (a checkpoint and sampler settings) rolled out and scored side by side.

    python bench/levers.py --out reports/levers/sampling \
        --variant "fixed=checkpoints/niva_cpu/last.pt:noise=fixed" \
        --variant "fresh=checkpoints/niva_cpu/last.pt:noise=fresh" \
        --variant "fresh-t0.7=checkpoints/niva_cpu/last.pt:noise=fresh,noise_scale=0.7"

A variant is ``NAME=CHECKPOINT[:key=value,...]`` with ``NivaPolicy`` keyword arguments (``noise``,
``noise_scale``, ``constraints``, ``n_map``, ``n_agent``) and ``policy=niva-oracle-latents`` for the oracle that
takes every agent's latents from its logged future. Constant velocity and log replay are scored in the same run
(``--no-baselines`` leaves them out). Every row: the WOSAC 2024 buckets from the fast engine (held to the official
one), the rates, and from ``niva.wosac.diagnose`` the stationary-agent drift and the share of looping rollouts.
Resumable: rollouts and scores already in OUT are reused. Writes ``OUT/levers.json`` and ``OUT/levers.md``; rows
an earlier invocation wrote there for variants this one does not run are kept, after this run's rows and marked
``earlier_run`` (their paired differences, if any, are to that run's reference).
``--reference NAME``: every other row also gets its paired difference to that row in realism and minADE (the mean
over the scenarios both scored, with a 95 % scenario-bootstrap interval, ``niva.wosac.control_metrics``), and
the share of scenarios where it scores the higher realism.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from niva.atomic import atomic_write_text  # noqa: E402

KEYS = ("realism_meta_metric", "kinematic_metrics", "interactive_metrics", "map_based_metrics", "min_ade",
        "simulated_collision_rate", "simulated_offroad_rate", "simulated_traffic_light_violation_rate")
SHORT = ("realism", "kinematic", "interactive", "map", "minADE", "collision", "offroad", "red light")


FLOAT_OPTIONS = ("noise_scale", "safety_gap", "rest_speed", "gap_brake", "noise_rho", "road_guard_pivot", "gap_heading",
                 "lane_keep", "lane_keep_dead_zone", "red_light_brake")


def parse_variant(text: str) -> tuple[str, dict]:
    name, _, rest = text.partition("=")
    ckpt, _, opts = rest.partition(":")
    kwargs: dict = {"checkpoint": ckpt}
    for item in filter(None, opts.split(",")):
        k, _, v = item.partition("=")
        kwargs[k] = float(v) if k in FLOAT_OPTIONS else (int(v) if k in ("n_map", "n_agent") else v)
    if not name or not ckpt:
        raise SystemExit(f"--variant {text!r}: expected NAME=CHECKPOINT[:key=value,...]")
    return name, kwargs


def run_one(name: str, policy: str, kwargs: dict, data: str, out: Path, args) -> tuple[dict, list[dict]]:
    """One variant rolled out and scored: its row, and the per-scenario records of this run's scenarios (what the
    paired differences of ``--reference`` are computed from)."""
    from niva.jobs.evaluate import evaluate
    from niva.jobs.rollout_writer import run_rollouts
    from niva.wosac.diagnose import diagnose_run
    from niva.wosac.rollout_folder import rollouts_dir

    target = out / name
    t0 = time.perf_counter()
    run_rollouts(policy, data, target, num_rollouts=args.rollouts, max_scenarios=args.max_scenarios,
                 batch_size=8, policy_kwargs=kwargs, progress=False)
    roll_s = time.perf_counter() - t0
    doc, result = evaluate(rollouts_dir(target), data, target, name, engine="fast", max_scenarios=args.max_scenarios,
                      bootstrap=200, progress=False)
    diag = diagnose_run(data, rollouts_dir(target), args.max_scenarios)["by_type"]
    row = {"variant": name, "policy": policy, **{k: v for k, v in kwargs.items()},
           **{k: doc[k]["value"] for k in KEYS}, "realism_ci95": doc["realism_meta_metric"]["ci95"],
           "n_scenarios": doc["n_scenarios"], "rollout_ms_per_scenario": doc["ms_per_scenario"]["rollout"],
           "rollout_wall_s_this_run": roll_s,
           "stationary_drift_m": {t: d["stationary_sim_final_displacement"] for t, d in diag.items()},
           "stationary_agents": {t: d["stationary_agents"] for t, d in diag.items()},
           "loop_fraction": diag["all"]["sim_loop_fraction"],
           "min_ade_by_type": {t: d["min_ade"] for t, d in diag.items()}}
    print(f"{name:28s} realism {row['realism_meta_metric']:.4f}  minADE {row['min_ade']:.2f}  "
          f"coll {row['simulated_collision_rate']:.3f}  offroad {row['simulated_offroad_rate']:.3f}  "
          f"drift {row['stationary_drift_m']['all']}  loops {row['loop_fraction']:.3f}", flush=True)
    return row, result.records


PAIRED = (("realism_meta_metric", "metametric"), ("min_ade", "min_average_displacement_error"))


def check_reference(names: list[str], reference: str) -> None:
    """Exit with one line if ``reference`` names no variant (``main`` checks before any rollout)."""
    if reference not in names:
        raise SystemExit(f"--reference {reference!r}: no such variant (have {', '.join(names)})")


def add_paired(rows: list[dict], records: dict[str, list[dict]], reference: str) -> None:
    """``paired_vs_reference`` on every row but the reference: per metric ``{value, ci95, n}`` of row - reference,
    and ``realism_better_share``. ``records``: each variant's per-scenario records (``run_one``)."""
    from niva.wosac.control_metrics import paired_difference

    check_reference([r["variant"] for r in rows], reference)
    ref = records[reference]
    by_id = {r["scenario_id"]: r for r in ref}
    for r in rows:
        if r["variant"] == reference:
            continue
        mine = records[r["variant"]]
        paired = {key: paired_difference(mine, ref, field) for key, field in PAIRED}
        both = [m for m in mine if m["scenario_id"] in by_id]
        paired["realism_better_share"] = (sum(m["metametric"] > by_id[m["scenario_id"]]["metametric"] for m in both)
                                          / len(both)) if both else None
        r["paired_vs_reference"] = {"reference": reference, **paired}


def merge_rows(rows: list[dict], previous: list[dict]) -> list[dict]:
    """This run's ``rows``, then the ``previous`` rows (an earlier ``levers.json`` in the same folder) of variants
    this run did not score, marked ``earlier_run``: a second invocation adds to a study instead of erasing it."""
    names = {r["variant"] for r in rows}
    return rows + [{**r, "earlier_run": True} for r in previous if r["variant"] not in names]


def _read_rows(path: Path) -> list[dict]:
    """The rows of an earlier ``levers.json`` (none if there is no such file)."""
    if not path.exists():
        return []
    try:
        return json.loads(path.read_text())["rows"]
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise SystemExit(f"{path}: not a levers.json this script wrote ({e}); "
                         "move it away or pick another --out") from None


def _signed(e: dict | None, digits: int) -> str:
    if not e or e.get("value") is None:
        return "-"
    lo, hi = e["ci95"]
    return f"{e['value']:+.{digits}f} [{lo:+.{digits}f}, {hi:+.{digits}f}]"


def markdown(rows: list[dict]) -> str:
    lines = ["| variant | " + " | ".join(SHORT) + " | stationary drift m | loops |",
             "|---|" + "---|" * (len(SHORT) + 2)]
    for r in rows:
        drift = r["stationary_drift_m"].get("all")
        cells = [f"{r[k]:.4f}" if k != "min_ade" else f"{r[k]:.2f}" for k in KEYS]
        name = r["variant"] + (" (earlier run)" if r.get("earlier_run") else "")
        lines.append(f"| {name} | " + " | ".join(cells) +
                     f" | {'-' if drift is None else f'{drift:.2f}'} | {r['loop_fraction']:.3f} |")
    paired = [r for r in rows if "paired_vs_reference" in r]
    if paired:
        lines += ["", f"| variant | realism - {paired[0]['paired_vs_reference']['reference']} [95% CI] | "
                      "minADE - reference [95% CI] | scenarios with the higher realism |", "|---|---|---|---|"]
        for r in paired:
            p = r["paired_vs_reference"]
            share = p["realism_better_share"]
            name = r["variant"] + (" (earlier run)" if r.get("earlier_run") else "")
            lines.append(f"| {name} | {_signed(p['realism_meta_metric'], 4)} | {_signed(p['min_ade'], 2)} | "
                         f"{'-' if share is None else f'{share:.0%}'} |")
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--variant", action="append", default=[], help="NAME=CHECKPOINT[:key=value,...]")
    ap.add_argument("--data", default=str(ROOT / "data/synth/validation/*.tfrecord-*"))
    ap.add_argument("--out", type=Path, default=ROOT / "reports/levers")
    ap.add_argument("--rollouts", type=int, default=32)
    ap.add_argument("--max-scenarios", type=int, default=None)
    ap.add_argument("--no-baselines", action="store_true")
    ap.add_argument("--reference", default=None, help="variant the others get paired differences to")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    jobs = [] if args.no_baselines else \
        [("log-replay", "log-replay", {}), ("constant-velocity", "constant-velocity", {})]
    for name, kw in map(parse_variant, args.variant):
        policy = kw.pop("policy", "niva")  # e.g. policy=niva-oracle-latents (a diagnostic oracle)
        jobs.append((name, policy, kw))
    if args.reference:
        check_reference([name for name, _, _ in jobs], args.reference)
    rows, records = [], {}
    for name, policy, kw in jobs:
        row, records[name] = run_one(name, policy, kw, args.data, args.out, args)
        rows.append(row)
    base = {r["variant"]: r["realism_meta_metric"] for r in rows}
    if "log-replay" in base and "constant-velocity" in base:
        gap = base["log-replay"] - base["constant-velocity"]
        for r in rows:
            r["gap_closed"] = (r["realism_meta_metric"] - base["constant-velocity"]) / gap if gap else None
    if args.reference:
        add_paired(rows, records, args.reference)
    args.out.mkdir(parents=True, exist_ok=True)
    rows = merge_rows(rows, _read_rows(args.out / "levers.json"))
    atomic_write_text(args.out / "levers.json", json.dumps({"rows": rows, "data": args.data,
                                                            "rollouts": args.rollouts,
                                                            "max_scenarios": args.max_scenarios}, indent=1))
    atomic_write_text(args.out / "levers.md", markdown(rows))
    print(markdown(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
