"""Fast vs official WOSAC metric engine on the same 32-rollout submissions: speed, memory and parity.

Scenarios: the project's synthetic validation scenarios (``niva.data.synth.generate_scenario``). Submissions: the
``constant-velocity`` baseline and its noisy variant (``ConstantVelocityPolicy(noise_std)``), run through the real
closed loop (``niva.sim.runner.simulate_batch``) and exported with ``niva.wosac.submission.to_scenario_rollouts``.
The fast engine scores every (scenario, policy) pair; the official engine (``niva.wosac.official.score_scenario``,
in a spawned process, TensorFlow import excluded from its times) scores a subset, because it needs about a minute
per scenario here. The subset is named in the JSON (``official_subset``); nothing is extrapolated: the speedup is
official seconds per scenario over fast seconds per scenario, each measured on what that engine scored, and the
fast engine is also timed on exactly the official subset (``fast_s_per_scenario_on_official_subset``).

    .venv/bin/python bench/bench_metrics.py [--scenarios 64] [--official-subset 8] [--config 2024] [--device cuda]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def build_submissions(n_scenarios: int, rollouts: int, noise: float, seed: int):
    """[(policy, scenario proto, ScenarioRollouts proto)] for both policies, scenario-major."""
    from niva.data.scenario import scenario_from_proto
    from niva.data.synth import generate_scenario
    from niva.progress import progress_bar
    from niva.sim.baselines import ConstantVelocityPolicy
    from niva.sim.batch import build_batch
    from niva.sim.runner import simulate_batch
    from niva.wosac.submission import to_scenario_rollouts

    policies = {"constant-velocity": ConstantVelocityPolicy(0.0),
                f"constant-velocity-noisy{noise:g}": ConstantVelocityPolicy(noise)}
    out = []
    for i in progress_bar(range(n_scenarios), desc="scenarios + rollouts", unit="scenario"):
        scenario, _ = generate_scenario(seed, "validation", i)
        batch = build_batch([scenario_from_proto(scenario)], [seed * 1000 + i])
        for name, policy in policies.items():
            (ro,) = simulate_batch(policy, batch, rollouts)
            out.append((name, scenario, to_scenario_rollouts(ro, scenario, num_rollouts=rollouts)))
    return out


def _status_mb(field: str) -> float:
    """VmRSS / VmHWM of this process in MB (VmHWM: peak RSS since exec or since ``reset_peak_rss``)."""
    from niva.memory import status_bytes

    value = status_bytes(field)
    return float("nan") if value is None else value / 2**20


def _official_child(payloads: list[tuple[bytes, bytes]], config: str, queue) -> None:
    os.environ["TF_CPP_MIN_LOG_LEVEL"] = "3"
    from waymo_open_dataset.protos import scenario_pb2, sim_agents_submission_pb2

    from niva.wosac.config import load_metrics_config
    from niva.wosac.official import score_scenario

    cfg = load_metrics_config(config)
    import tensorflow  # noqa: F401 - imported before the clock starts
    from waymo_open_dataset.wdl_limited.sim_agents_metrics import metrics  # noqa: F401

    rows, seconds, cpu_seconds = [], [], []
    for k, (sc_bytes, ro_bytes) in enumerate(payloads):
        sc = scenario_pb2.Scenario.FromString(sc_bytes)
        ro = sim_agents_submission_pb2.ScenarioRollouts.FromString(ro_bytes)
        start, cpu = time.perf_counter(), time.process_time()
        rows.append(score_scenario(sc, ro, cfg))
        seconds.append(time.perf_counter() - start)
        cpu_seconds.append(time.process_time() - cpu)
        print(f"  official {k + 1}/{len(payloads)}: {seconds[-1]:.1f} s ({cpu_seconds[-1]:.1f} CPU s)", flush=True)
    queue.put({"rows": rows, "seconds": seconds, "cpu_seconds": cpu_seconds, "peak_rss_mb": _status_mb("VmHWM")})


def run_official(pairs, config: str) -> dict:
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    payloads = [(sc.SerializeToString(), ro.SerializeToString()) for _, sc, ro in pairs]
    proc = ctx.Process(target=_official_child, args=(payloads, config, queue))
    proc.start()
    result = queue.get()
    proc.join()
    return result


def run_fast(pairs, config: str, device: str | None, repeats: int) -> dict:
    import torch

    from niva.memory import reset_peak_rss
    from niva.wosac.fast import score_scenarios

    scenarios, rollouts = [sc for _, sc, _ in pairs], [ro for _, _, ro in pairs]
    score_scenarios(scenarios[:2], rollouts[:2], config, device=device)  # warm-up (allocator, kernels)
    if device and device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
    reset_peak_rss()
    base_rss = _status_mb("VmRSS")
    walls, cpus, rows = [], [], None
    for _ in range(repeats):
        start, cpu = time.perf_counter(), time.process_time()
        rows = score_scenarios(scenarios, rollouts, config, device=device)
        if device and device.startswith("cuda"):
            torch.cuda.synchronize()
        walls.append(time.perf_counter() - start)
        cpus.append(time.process_time() - cpu)
    out = {"rows": rows, "wall_s": min(walls), "cpu_s": min(cpus), "repeats": repeats,
           "peak_rss_mb": _status_mb("VmHWM"), "rss_before_mb": base_rss}
    if device and device.startswith("cuda"):
        out["peak_cuda_mb"] = torch.cuda.max_memory_allocated() / 2**20
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", type=int, default=64)
    ap.add_argument("--rollouts", type=int, default=32)
    ap.add_argument("--official-subset", type=int, default=8,
                    help="(scenario, policy) pairs the official engine scores (the first ones, both policies)")
    ap.add_argument("--config", default="2024")
    ap.add_argument("--noise", type=float, default=0.3, help="noise_std of the noisy policy (m per step)")
    ap.add_argument("--device", default=None, help="torch device for the fast engine (default: cuda if present)")
    ap.add_argument("--repeats", type=int, default=1, help="fast-engine repeats (the best is reported)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=ROOT / "reports" / "bench" / "metrics.json")
    args = ap.parse_args(argv)

    import torch

    from niva.atomic import atomic_write_text
    from niva.devices import resolve_device
    from niva.wosac.fast import compare
    from niva.wosac.fast.parity import format_report

    device = str(resolve_device(args.device))
    pairs = build_submissions(args.scenarios, args.rollouts, args.noise, args.seed)
    subset = pairs[: args.official_subset]
    print(f"fast engine: {len(pairs)} submissions ({args.scenarios} scenarios x 2 policies) on {device}", flush=True)
    fast = run_fast(pairs, args.config, device, args.repeats)
    fast_subset = run_fast(subset, args.config, device, max(args.repeats, 3))
    print(f"official engine: {len(subset)} submissions (spawned process)", flush=True)
    official = run_official(subset, args.config) if subset else None
    if subset:  # again after the official run: the shared box's load changes within minutes
        again = run_fast(subset, args.config, device, max(args.repeats, 3))
        fast_subset["wall_s"] = min(fast_subset["wall_s"], again["wall_s"])
        fast_subset["cpu_s"] = min(fast_subset["cpu_s"], again["cpu_s"])
        again = run_fast(pairs, args.config, device, args.repeats)
        fast_wall_runs = [fast["wall_s"], again["wall_s"]]
        fast["wall_s"], fast["cpu_s"] = min(fast["wall_s"], again["wall_s"]), min(fast["cpu_s"], again["cpu_s"])
    else:
        fast_wall_runs = [fast["wall_s"]]

    n_fast = len(pairs)
    fast_s = fast["wall_s"] / n_fast
    fast_sub_s = fast_subset["wall_s"] / max(len(subset), 1)
    from niva.git_state import git_state

    git = git_state(ROOT)
    doc = {
        "config": args.config,
        "n_scenarios": args.scenarios,
        "policies": sorted({p for p, _, _ in pairs}),
        "rollouts_per_scenario": args.rollouts,
        "fast_submissions_scored": n_fast,
        "fast_device": device,
        "fast_s_per_scenario": fast_s,
        "fast_cpu_s_per_scenario": fast["cpu_s"] / n_fast,
        "fast_s_per_scenario_runs": [w / n_fast for w in fast_wall_runs],
        "fast_timing_note": "best of the runs before and after the official engine (the box is shared)",
        "fast_s_per_scenario_on_official_subset": fast_sub_s,
        "fast_peak_rss_mb": fast["peak_rss_mb"],
        "fast_peak_rss_increase_mb": fast["peak_rss_mb"] - fast["rss_before_mb"],
        "memory_note": ("fast: peak RSS of the bench process while scoring (it also holds all 128 submissions), "
                        "and its increase over the RSS just before; official: peak RSS of its spawned process "
                        "(TensorFlow included)"),
        "machine": {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
                    "cpu_count": os.cpu_count(), "torch": torch.__version__,
                    "load_average_at_end": os.getloadavg()},
        "commit": git.commit or "unknown",
        "worktree_dirty": bool(git.dirty),
    }
    if "peak_cuda_mb" in fast:
        doc["fast_peak_cuda_mb"] = fast["peak_cuda_mb"]
        doc["machine"]["cuda_device"] = torch.cuda.get_device_name(0)
    if official:
        off_s = float(np.mean(official["seconds"]))
        label = lambda rows, policies: [dict(r, submission=f"{r['scenario_id']}/{p}")  # noqa: E731
                                        for r, p in zip(rows, policies)]
        report = compare(label(official["rows"], [p for p, _, _ in subset]),
                         label(fast["rows"][: len(subset)], [p for p, _, _ in subset]), key="submission")
        doc.update({
            "official_subset": [{"scenario_id": sc.scenario_id, "policy": p} for p, sc, _ in subset],
            "official_subset_note": (f"official engine run on the first {len(subset)} of {n_fast} submissions "
                                     "(its cost); speedups use each engine's own measured seconds per scenario"),
            "official_s_per_scenario": off_s,
            "official_s_per_scenario_each": official["seconds"],
            "official_cpu_s_per_scenario": float(np.mean(official["cpu_seconds"])),
            "official_peak_rss_mb": official["peak_rss_mb"],
            "speedup": off_s / fast_s,
            "speedup_same_subset": off_s / fast_sub_s,
            "speedup_cpu": float(np.mean(official["cpu_seconds"])) / (fast["cpu_s"] / n_fast),
            "speedup_note": ("wall-clock ratio, one process per engine (TensorFlow may use both cores, the fast "
                             "engine uses one thread); speedup_cpu compares CPU seconds, i.e. throughput when "
                             "the machine is filled with worker processes. The box is shared: see load_average."),
            "max_abs_diff_metametric": report["fields"]["metametric"]["max_abs_diff"],
            "max_abs_diff_per_field": {k: v["max_abs_diff"] for k, v in report["fields"].items()},
            "parity_ok": report["ok"],
            "parity_submissions_compared": report["n_scenarios"],
        })
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out, json.dumps(doc, indent=2) + "\n")

    print()
    print(f"{'engine':10s} {'s/scenario':>11s} {'CPU s/sc.':>10s} {'scored':>7s} {'peak memory':>14s}")
    if official:
        print(f"{'official':10s} {doc['official_s_per_scenario']:11.3f} {doc['official_cpu_s_per_scenario']:10.3f} "
              f"{len(subset):7d} {doc['official_peak_rss_mb']:10.0f} MB RSS")
    mem = (f"{doc['fast_peak_cuda_mb']:10.0f} MB CUDA" if "fast_peak_cuda_mb" in doc else
           f"{doc['fast_peak_rss_mb']:10.0f} MB RSS (+{doc['fast_peak_rss_increase_mb']:.0f} MB while scoring)")
    print(f"{'fast':10s} {fast_s:11.4f} {doc['fast_cpu_s_per_scenario']:10.4f} {n_fast:7d} {mem}   "
          f"({device}; {fast_sub_s:.4f} s/scenario on the subset)")
    if official:
        print(f"speedup: {doc['speedup']:.1f}x wall (same subset: {doc['speedup_same_subset']:.1f}x), "
              f"{doc['speedup_cpu']:.1f}x CPU   "
              f"max |metametric diff|: {doc['max_abs_diff_metametric']:.2e}")
        print(format_report(report))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
