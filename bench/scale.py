"""Scaling benchmark of the executors: local process pools vs a Dask cluster of 1 and 2 workers, in one run.

Measured on WOMD-sized synthetic scenes (``niva synth --profile womd``: ~45-90 sim agents, ~190 lane segments; the
profile of every figure is recorded in the JSON), each executor on the same scenarios, in fresh output folders:

- ``*_scn_per_s``: scenarios per second of rollouts (``--policy``, ``--rollouts``) + fast-engine scoring, wall time
  of ``run_rollouts`` + ``score_dataset(engine="fast")`` from the first task to the last result. Long-lived processes
  are warmed first (this process and every Dask worker import PyTorch, the fast engine and the policy's module:
  ``cluster_start_s`` includes it); the local executor's rollout pool is spawned per job, so its imports count, as in
  every local job;
- ``*_official_scn_per_s``: scenarios per second of official-engine scoring alone (``--official-scenarios``), wall
  time including each pool's TensorFlow import (what a job pays), and each scenario's own scoring seconds;
- ``scheduler_overhead_ms_per_task``: wall time per no-op task, ``--noop-tasks`` submitted at once to a one-worker
  ``local:1`` cluster and all results gathered (the per-task cost of the scheduler + worker + client round trip
  when tasks queue, i.e. the serial cost the model charges per task); ``round_trip_ms`` is one no-op task at a time;
- ``identical``: whether every executor wrote byte-identical rollout files and equal metrics (it must be true);
- ``projection``: a MODEL, not a measurement - wall hours for the 44,920-scenario WOMD test split on N machines of
  C cores, from the per-scenario costs measured here on one Dask worker and the measured per-task overhead (the
  formula and every assumption are in the JSON and printed).

    .venv/bin/python bench/scale.py                 # the measured run (make bench-scale): NIVA, 32 rollouts
    .venv/bin/python bench/scale.py --quick         # a few minutes: constant velocity, fewer scenarios (a smoke run)

Written atomically to ``reports/bench/scale.json`` (``--out``; a quick run writes ``scale-quick.json``).
"""

from __future__ import annotations

import argparse
import filecmp
import json
import math
import os
import platform
import shutil
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

PROFILE = "womd"
WOMD_TEST_SCENARIOS = 44_920
MACHINES = (1, 2, 4, 8, 16, 32, 64)
CORES = (16, 32, 64)


def _args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true",
                   help="smoke run: constant velocity, 4 scenarios, 1 official scenario, 200 no-op tasks")
    p.add_argument("--scenarios", type=int, default=None, help="scenarios per executor (default 8; quick 4)")
    p.add_argument("--official-scenarios", type=int, default=None,
                   help="scenarios scored by the official engine per executor (default 2; quick 1; 0 skips it)")
    p.add_argument("--rollouts", type=int, default=32, help="rollouts per scenario (default 32)")
    p.add_argument("--policy", default=None, help="policy (default niva with --checkpoint; quick constant-velocity)")
    p.add_argument("--checkpoint", default=str(ROOT / "models" / "niva_cpu.pt"), help="NIVA checkpoint")
    p.add_argument("--workers", type=int, default=2, help="processes of the local executor (default 2)")
    p.add_argument("--per-shard", type=int, default=4,
                   help="scenarios per data shard (the rollout task unit; default 4, so the workers share them)")
    p.add_argument("--noop-tasks", type=int, default=None,
                   help="no-op tasks for the overhead (default 1000; quick 200)")
    p.add_argument("--data", default=None, help="data folder (default data/bench-womd[-quick], generated if missing)")
    p.add_argument("--work", default=None, help="scratch folder (default reports/bench/scale-work)")
    p.add_argument("--out", default=None,
                   help="default reports/bench/scale.json "
                        "(quick: reports/bench/scale-quick.json, never the measured file)")
    a = p.parse_args()
    a.scenarios = a.scenarios or (4 if a.quick else 8)
    a.official_scenarios = (1 if a.quick else 2) if a.official_scenarios is None else a.official_scenarios
    a.policy = a.policy or ("constant-velocity" if a.quick else "niva")
    a.noop_tasks = a.noop_tasks or (200 if a.quick else 1000)
    a.data = Path(a.data or ROOT / "data" / ("bench-womd-quick" if a.quick else "bench-womd"))
    a.work = Path(a.work or ROOT / "reports" / "bench" / ("scale-work-quick" if a.quick else "scale-work"))
    a.out = a.out or str(ROOT / "reports" / "bench" / ("scale-quick.json" if a.quick else "scale.json"))
    return a


def ensure_data(args) -> list[str]:
    """The WOMD-sized validation scenarios, generated once into ``args.data`` (only the validation split)."""
    from niva.data.synth.writer import PROFILES, write_dataset
    from niva.data.womd import expand_paths, split_glob

    count = max(args.scenarios, args.official_scenarios)
    t0 = time.perf_counter()
    manifest = write_dataset(args.data, {"validation": count}, profile=PROFILE,
                             options=dict(PROFILES[PROFILE]["options"]), workers=args.workers, progress=True,
                             scenarios_per_shard=args.per_shard)
    print(f"data: {count} '{PROFILE}' validation scenarios in {args.data} ({time.perf_counter() - t0:.0f} s)")
    args.manifest = manifest
    return [str(p) for p in expand_paths(split_glob(args.data, "validation"))]


def scene_stats(paths: list[str], n: int) -> dict:
    import numpy as np

    from niva.data.womd import iter_scenario_arrays

    agents = []
    for path in paths:
        for _, arrays in iter_scenario_arrays(path):
            agents.append(int(arrays.is_sim_agent.sum()))
            if len(agents) >= n:
                break
        if len(agents) >= n:
            break
    return {"scenarios": len(agents), "sim_agents_mean": float(np.mean(agents)), "sim_agents_min": min(agents),
            "sim_agents_max": max(agents)}


def lane_stats(paths: list[str], n: int) -> dict:
    import numpy as np

    from niva.data.womd import read_scenarios

    lanes = []
    for scenario in read_scenarios(paths):
        lanes.append(sum(1 for f in scenario.map_features if f.HasField("lane")))
        if len(lanes) >= n:
            break
    return {"lanes_mean": float(np.mean(lanes)), "lanes_min": min(lanes), "lanes_max": max(lanes)}


def _warm(policy: str) -> None:
    """First-use imports of a long-lived process (PyTorch, the fast engine, the runner, the policy's module)."""
    import niva.jobs.rollout_writer  # noqa: F401
    import niva.wosac.fast  # noqa: F401
    import niva.wosac.official  # noqa: F401 - the guard helpers only (TensorFlow is imported by the first official task)
    import niva.wosac.scoring  # noqa: F401
    import niva.wosac.submission  # noqa: F401
    from niva.sim.registry import get_policy
    from niva.wosac.config import load_metrics_config

    load_metrics_config("2024")

    if not policy.startswith("niva"):
        get_policy(policy)
    else:
        import niva.sim.niva_policy  # noqa: F401


def make_executor(kind: str, policy: str):
    """The executor and its start-up seconds (a Dask cluster: workers up and warmed, as long-lived workers are)."""
    from niva.executor import DaskExecutor, LocalExecutor

    if kind == "local":
        return LocalExecutor(), 0.0
    n = {"dask_1": 1, "dask_2": 2}[kind]
    ex = DaskExecutor(f"local:{n}")
    t0 = time.perf_counter()
    ex.client.wait_for_workers(n, timeout=120)
    ex.client.run(_warm, policy)
    return ex, time.perf_counter() - t0


def run_executor(kind: str, args, data: list[str]) -> dict:
    """Rollouts + fast scoring, then official scoring alone, with one executor; fresh folders."""
    from niva.jobs.rollout_writer import run_rollouts
    from niva.wosac.scoring import score_dataset

    out = args.work / kind
    shutil.rmtree(out, ignore_errors=True)
    kwargs = {"checkpoint": args.checkpoint} if args.policy.startswith("niva") else {}
    ex, start_s = make_executor(kind, args.policy)
    res: dict = {"executor": kind if kind == "local" else f"dask local:{kind[-1]}", "cluster_start_s": start_s,
                 "profile": PROFILE, "policy": args.policy, "rollouts": args.rollouts}
    with ex:
        t0 = time.perf_counter()
        summary = run_rollouts(args.policy, data, out, num_rollouts=args.rollouts, workers=args.workers,
                               max_scenarios=args.scenarios, policy_kwargs=kwargs, progress=False, executor=ex)
        t1 = time.perf_counter()
        fast = score_dataset(out / "rollouts", data, engine="fast", workers=args.workers, store_dir=out / "scoring",
                             max_scenarios=args.scenarios, progress=False, executor=ex)
        t2 = time.perf_counter()
        assert summary.simulated == args.scenarios and not summary.failed, (summary.simulated, summary.failed)
        assert len(fast.records) == args.scenarios and not fast.errors, fast.errors[:3]
        res.update(scenarios=args.scenarios, rollout_s=t1 - t0, fast_score_s=t2 - t1,
                   scn_per_s=args.scenarios / (t2 - t0), rollout_scn_per_s=args.scenarios / (t1 - t0),
                   fast_scn_per_s=args.scenarios / (t2 - t1),
                   policy_ms_per_scenario=summary.ms_per_scenario)
        res["fast_records"] = fast.records
        if args.official_scenarios:
            t3 = time.perf_counter()
            off = score_dataset(out / "rollouts", data, engine="official", workers=args.workers,
                                store_dir=out / "scoring", max_scenarios=args.official_scenarios, progress=False,
                                executor=ex)
            t4 = time.perf_counter()
            assert len(off.records) == args.official_scenarios and not off.errors, off.errors[:3]
            res.update(official_scenarios=args.official_scenarios, official_s=t4 - t3,
                       official_scn_per_s=args.official_scenarios / (t4 - t3),
                       official_score_s_per_scenario=sum(r["score_seconds"] for r in off.records) / len(off.records),
                       official_cpu_s_per_scenario=sum(r["score_cpu_seconds"] for r in off.records) / len(off.records))
            res["official_records"] = off.records
    print(f"[{kind}] rollouts {res['rollout_s']:.1f} s + fast {res['fast_score_s']:.1f} s for {args.scenarios} "
          f"scenarios: {res['scn_per_s']:.3f} scn/s"
          + (f"; official {res['official_s']:.1f} s for {args.official_scenarios}: "
             f"{res['official_scn_per_s']:.4f} scn/s" if args.official_scenarios else "")
          + (f"; cluster start {start_s:.1f} s" if start_s else ""))
    return res


def overhead(args) -> dict:
    """No-op tasks through a local:1 and a local:2 cluster: per task in bulk, and one at a time."""
    from concurrent.futures import wait

    from niva.executor import DaskExecutor, _noop

    out = {}
    for n in (1, 2):
        with DaskExecutor(f"local:{n}") as ex:
            ex.client.wait_for_workers(n, timeout=120)
            pool = ex.pool(1, name="noop")
            wait([pool.submit(_noop, i) for i in range(50)])  # warm: connections, function cache
            t0 = time.perf_counter()
            futures = [pool.submit(_noop, i) for i in range(args.noop_tasks)]
            wait(futures)
            bulk = (time.perf_counter() - t0) / args.noop_tasks
            assert [f.result() for f in futures] == list(range(args.noop_tasks))
            rt = []
            for i in range(50):
                t = time.perf_counter()
                pool.submit(_noop, i).result()
                rt.append(time.perf_counter() - t)
            pool.close()
        out[f"dask_{n}"] = {"bulk_ms_per_task": 1000 * bulk, "round_trip_ms": 1000 * sorted(rt)[len(rt) // 2],
                            "tasks": args.noop_tasks}
        print(f"[overhead dask local:{n}] {1000 * bulk:.2f} ms per no-op task in bulk ({args.noop_tasks} tasks), "
              f"{out[f'dask_{n}']['round_trip_ms']:.2f} ms round trip (median of 50)")
    return out


def identical(args, runs: dict) -> dict:
    from niva.wosac.aggregate import METRIC_FIELDS

    base = args.work / "local" / "rollouts"
    names = sorted(p.name for p in base.glob("*.binproto"))
    verdict = {"rollout_files": len(names)}
    for kind in runs:
        if kind == "local":
            continue
        other = args.work / kind / "rollouts"
        same_files = names == sorted(p.name for p in other.glob("*.binproto")) and all(
            filecmp.cmp(base / n, other / n, shallow=False) for n in names)
        same_metrics = True
        for key in ("fast_records", "official_records"):
            a = {r["scenario_id"]: r for r in runs["local"].get(key, [])}
            b = {r["scenario_id"]: r for r in runs[kind].get(key, [])}
            same_metrics &= a.keys() == b.keys() and all(
                a[s][f] == b[s][f] or (a[s][f] != a[s][f] and b[s][f] != b[s][f]) for s in a for f in METRIC_FIELDS)
        verdict[kind] = {"rollouts_byte_identical": same_files, "metrics_equal": same_metrics}
    verdict["all"] = all(v["rollouts_byte_identical"] and v["metrics_equal"] for k, v in verdict.items()
                         if isinstance(v, dict))
    return verdict


def projection(runs: dict, ovh: dict) -> dict:
    """The model: per-scenario one-core costs measured on one Dask worker, per-task overhead measured on no-ops."""
    from niva.jobs.rollout_writer import DASK_TASK_SCENARIOS
    from niva.wosac.scoring import DASK_OFFICIAL_GROUP, FAST_BATCH

    one = runs["dask_1"]
    s = WOMD_TEST_SCENARIOS
    c_roll = one["rollout_s"] / one["scenarios"]
    c_fast = one["fast_score_s"] / one["scenarios"]
    c_off = one.get("official_score_s_per_scenario")
    o = ovh["dask_1"]["bulk_ms_per_task"] / 1000.0
    tasks_roll, tasks_fast = math.ceil(s / DASK_TASK_SCENARIOS), math.ceil(s / FAST_BATCH)
    tasks_off = math.ceil(s / DASK_OFFICIAL_GROUP)
    grid = []
    for n in MACHINES:
        for c in CORES:
            slots = n * c
            t_roll = s * c_roll / min(slots, tasks_roll)
            t_fast = s * c_fast / min(slots, tasks_fast)
            t_over = (tasks_roll + tasks_fast) * o
            row = {"machines": n, "cores_per_machine": c, "rollouts_h": t_roll / 3600, "fast_scoring_h": t_fast / 3600,
                   "overhead_h": t_over / 3600, "rollouts_plus_fast_h": (t_roll + t_fast + t_over) / 3600}
            if c_off is not None:
                row["official_h"] = (s * c_off / min(slots, tasks_off) + tasks_off * o) / 3600
            grid.append(row)
    return {
        "kind": "model, not a measurement",
        "scenarios": s,
        "formula": ("T(N, C) = S*c_roll/min(N*C, ceil(S/32)) + S*c_fast/min(N*C, ceil(S/64)) "
                    "+ (ceil(S/32) + ceil(S/64))*o; official: T_off(N, C) = S*c_off/min(N*C, ceil(S/4)) + ceil(S/4)*o"
                    "; S = 44,920 scenarios, N machines of C cores"),
        "assumptions": [
            "one Dask worker process per core (--nthreads 1), every machine as fast per core as this one",
            f"c_roll, c_fast: wall seconds per scenario of rollouts and fast scoring on ONE Dask worker here "
            f"(dask_1), policy {one['policy']}, {one['rollouts']} rollouts, profile {PROFILE}",
            "c_off: the official engine's own seconds per scenario on one worker (score_seconds), TF import excluded",
            f"task sizes as the executor cuts them: rollouts {DASK_TASK_SCENARIOS} consecutive scenarios of a shard "
            f"(plain TFRecords, as WOMD ships them), fast scoring {FAST_BATCH}, official {DASK_OFFICIAL_GROUP}; at "
            "most that many tasks run at once",
            "o: the no-op per-task cost through the scheduler, charged serially for every task (an upper bound: "
            "the scheduler overlaps it with the work)",
            "not modelled: data staging, shared-storage bandwidth, cluster start-up (cluster_start_s), stragglers",
        ],
        "inputs": {"c_roll_s": c_roll, "c_fast_s": c_fast, "c_off_s": c_off, "o_s": o, "rollout_tasks": tasks_roll,
                   "fast_tasks": tasks_fast, "official_tasks": tasks_off, "fast_batch": FAST_BATCH,
                   "official_group": DASK_OFFICIAL_GROUP},
        "grid": grid,
    }


def main() -> int:
    args = _args()
    from niva.atomic import atomic_write_text

    started = time.perf_counter()
    _warm(args.policy)  # this process runs the local executor's fast scoring: no first-use import in its timing
    import torch

    # One thread in this process too, as in every worker of both executors (a local job with a single shard runs
    # its rollouts here; with PyTorch's default threads on a shared 2-core box they ran ~17x slower, see README).
    torch.set_num_threads(1)
    data = ensure_data(args)
    stats = {**scene_stats(data, args.scenarios), **lane_stats(data, args.scenarios)}
    print(f"scenes: {stats}")
    runs = {kind: run_executor(kind, args, data) for kind in ("local", "dask_1", "dask_2")}
    ovh = overhead(args)
    same = identical(args, runs)
    model = projection(runs, ovh)
    doc = {
        "what": "executor scaling: local pools vs Dask local:1 / local:2 on this machine (bench/scale.py)",
        "quick": args.quick,
        "local_scn_per_s": runs["local"]["scn_per_s"],
        "dask_1_scn_per_s": runs["dask_1"]["scn_per_s"],
        "dask_2_scn_per_s": runs["dask_2"]["scn_per_s"],
        "local_official_scn_per_s": runs["local"].get("official_scn_per_s"),
        "dask_1_official_scn_per_s": runs["dask_1"].get("official_scn_per_s"),
        "dask_2_official_scn_per_s": runs["dask_2"].get("official_scn_per_s"),
        "scheduler_overhead_ms_per_task": ovh["dask_1"]["bulk_ms_per_task"],
        "identical": same["all"],
        "figures": {
            "*_scn_per_s": f"rollouts ({args.policy}, {args.rollouts} rollouts) + fast scoring, profile {PROFILE}, "
                           f"{args.scenarios} scenarios per executor",
            "*_official_scn_per_s": f"official scoring alone, profile {PROFILE}, {args.official_scenarios} scenarios "
                                    "per executor, TF import included",
            "scheduler_overhead_ms_per_task": "no-op tasks (no scenario, no profile), bulk on local:1",
            "local": f"LocalExecutor, --workers {args.workers} (rollouts in up to {args.workers} spawned processes, "
                     "one per shard, or in the job's process for a single shard; fast scoring in the job's process; "
                     "official in a spawned pool); one PyTorch thread per process, as on the Dask workers",
        },
        "profile": PROFILE,
        "scene_stats": stats,
        "data": {"dir": str(args.data), "scenarios_per_shard": args.per_shard,
                 "generator_version": args.manifest.get("generator_version"),
                 "options": args.manifest.get("options")},
        "runs": {k: {kk: vv for kk, vv in v.items() if not kk.endswith("_records")} for k, v in runs.items()},
        "overhead": ovh,
        "identity": same,
        "projection": model,
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
                    "load_avg_at_end": os.getloadavg()},
        "wall_s": time.perf_counter() - started,
    }
    out = Path(args.out)
    atomic_write_text(out, json.dumps(doc, indent=1, default=float) + "\n")
    print(f"\nidentical results across executors: {same['all']}")
    print(f"scn/s (rollouts + fast): local {doc['local_scn_per_s']:.3f}, dask 1 worker {doc['dask_1_scn_per_s']:.3f}, "
          f"dask 2 workers {doc['dask_2_scn_per_s']:.3f}; scheduler overhead "
          f"{doc['scheduler_overhead_ms_per_task']:.2f} ms/task")
    print(f"\nPROJECTION (a model, not a measurement): {model['formula']}")
    for a in model["assumptions"]:
        print(f"  - {a}")
    inputs = {k: round(v, 4) if isinstance(v, float) else v for k, v in model["inputs"].items()}
    print(f"  inputs: {json.dumps(inputs)}")
    print(f"  {'machines':>8} {'cores':>5} {'rollouts+fast h':>16} {'official h':>11}")
    for row in model["grid"]:
        off = f"{row['official_h']:11.2f}" if "official_h" in row else f"{'-':>11}"
        print(f"  {row['machines']:>8} {row['cores_per_machine']:>5} {row['rollouts_plus_fast_h']:16.2f} {off}")
    print(f"\nwritten {out} ({doc['wall_s']:.0f} s)")
    return 0 if same["all"] else 1


if __name__ == "__main__":
    sys.exit(main())
