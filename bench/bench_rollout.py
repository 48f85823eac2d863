"""Rollout speed of the NIVA sampler (``make bench-rollout``): ms per scenario for 32 rollouts x 80 steps.

Measured side by side in one run, on the same scenarios and the same model:

  (a) the cached, batched sampler: the scenario's 32 rollouts (and all scenarios) as rows of one batch, the
      temporal key/value cache (one new token per agent per step); on a CPU in row chunks (``rows_per_call``),
      and - reported beside it - as one call;
  (b) the same sampler re-encoding the whole simulated past at every step (``cached=False``);
  (c) the 32 rollouts run one at a time (R = 1, cached), each scenario alone.

(a) and (c) are timed ``--repeats`` times (default 3), alternating, and their medians compared. Then the ratios
(targets: a >= 5x faster than b, a >= 10x faster than c) and (a) at N_map in {64, 128, 256} x
N_agent in {2, 5}. Writes ``reports/bench/rollout.json`` (every figure, the machine, the commit, the load).

Re-encoding costs O(T^2) per rollout, which on a 2-core CPU takes many minutes for 80 steps; by default on a CPU
(b) is therefore timed over the first ``--reencode-steps`` (20) steps only and compared with (a) timed over the
same steps. Because (b)'s per-step cost grows with every step while (a)'s does not, that ratio is a LOWER bound of
the 80-step ratio; ``--reencode-steps 80`` measures it in full (the GPU script does). The JSON says which.

Scenarios come from the project's synthetic generator (in memory, no data set needed), or from a ``--scenes``
file written by ``--export-scenes`` (model features only: the GPU script uses it so that the GPU machine needs
nothing but torch, numpy and pyyaml).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from niva.data.features import SceneFeatures, collate, scene_features  # noqa: E402
from niva.devices import resolve_device  # noqa: E402
from niva.git_state import git_state  # noqa: E402
from niva.model.config import NivaConfig  # noqa: E402
from niva.model.niva import Niva  # noqa: E402
from niva.sim.sampler import ClosedLoopSampler, SamplerOptions, auto_rows_per_call  # noqa: E402

PAPER_MS_128_5 = 35.7  # spec section 8, the paper's GPU figure at N_map 128 / N_agent 5 (reference only)


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="auto", help="cpu | cuda | auto")
    p.add_argument("--model", default="auto",
                   help="cpu | paper | PATH.pt (auto: on CPU the shipped models/niva_cpu.pt if present, else the cpu "
                        "profile; on GPU the paper configuration). Speed does not depend on the weights.")
    p.add_argument("--scenarios", type=int, default=None, help="scenarios (default: 1 on CPU, 8 on GPU)")
    p.add_argument("--agents", type=int, default=None,
                   help="agents per generated scenario (default: 16 on CPU, the generator's 12-48 on GPU; 0 = the "
                        "generator's)")
    p.add_argument("--rollouts", type=int, default=32)
    p.add_argument("--steps", type=int, default=80)
    p.add_argument("--reencode-steps", type=int, default=None,
                   help="steps timed for (b) (default: 20 on CPU, all on GPU)")
    p.add_argument("--threads", type=int, default=None,
                   help="torch intra-op threads (default: 1 on CPU - on a shared 2-core box torch's pool only adds "
                        "contention - and torch's default on GPU)")
    p.add_argument("--repeats", type=int, default=3,
                   help="timed runs of (a) and (c), interleaved; their medians are reported (a shared box is noisy)")
    p.add_argument("--no-grid", action="store_true", help="skip the N_map x N_agent grid")
    p.add_argument("--scenes", type=Path, default=None, help="a features file from --export-scenes")
    p.add_argument("--export-scenes", type=Path, default=None, help="write the generated scenes' features and exit")
    p.add_argument("--json", type=Path, default=ROOT / "reports" / "bench" / "rollout.json")
    return p.parse_args(argv)


def generated_scenes(n: int, agents: int | None, cfg: NivaConfig) -> list[SceneFeatures]:
    from niva.data.scenario import scenario_from_proto
    from niva.data.synth.generate import generate_scenario

    out = []
    for i in range(n):
        proto, _ = generate_scenario(20260, "validation", i, num_agents=agents)
        arr = scenario_from_proto(proto)
        out.append(scene_features(arr, cfg.replace(max_agents=max(cfg.max_agents, int(arr.is_sim_agent.sum())))))
    return out


def load_model(spec: str, device: torch.device) -> tuple[Niva, str]:
    if spec == "auto":
        default = ROOT / "models" / "niva_cpu.pt"  # the shipped default checkpoint
        spec = "paper" if device.type == "cuda" else (str(default) if default.is_file() else "cpu")
    if spec in ("cpu", "paper", "tiny"):
        torch.manual_seed(0)
        return Niva(NivaConfig.profile(spec)).to(device).eval(), f"profile {spec} (random init)"
    from niva.model.checkpoint import load_checkpoint

    model, _ = load_checkpoint(spec, map_location=device)
    return model.eval(), f"checkpoint {spec}"


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(fn, device) -> float:
    sync(device)
    t0 = time.perf_counter()
    fn()
    sync(device)
    return time.perf_counter() - t0


def machine(device: torch.device) -> dict:
    cpu = ""
    try:
        cpu = next(ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name"))
    except (OSError, StopIteration):
        pass
    info = {"platform": platform.platform(), "python": platform.python_version(), "torch": torch.__version__,
            "cpu": cpu, "cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(), "device": str(device)}
    if device.type == "cuda":
        info["gpu"] = torch.cuda.get_device_name(device)
    return info


def loadavg() -> list[float] | None:
    try:
        return [float(x) for x in open("/proc/loadavg").read().split()[:3]]
    except OSError:
        return None


def main(argv=None) -> int:
    args = parse_args(argv)
    device = resolve_device(args.device)
    gpu = device.type == "cuda"
    if args.threads or not gpu:
        torch.set_num_threads(args.threads or 1)
    model, model_desc = load_model(args.model, device)
    cfg = model.cfg
    n_scen = args.scenarios or (8 if gpu else 1)
    if args.scenes:
        scenes = torch.load(args.scenes, weights_only=False)[:n_scen]
    else:
        agents = args.agents if args.agents is not None else (None if gpu else 16)
        scenes = generated_scenes(n_scen, None if agents == 0 else agents, cfg)
    if args.export_scenes:
        args.export_scenes.parent.mkdir(parents=True, exist_ok=True)
        torch.save(scenes, args.export_scenes)
        print(f"wrote {len(scenes)} scenes to {args.export_scenes}")
        return 0
    batch = collate(scenes).to(device)
    B, N = batch.agent_mask.shape
    R, T = args.rollouts, args.steps
    T_b = min(T, args.reencode_steps or (T if gpu else 20))
    seeds = list(range(B))
    rows = auto_rows_per_call(device, N, cfg.n_map, cfg.d_model)
    # the checkpoint's own sampling defaults (noise, temperature, constraints, safety gap): what eval-val runs
    base = SamplerOptions(num_rollouts=R, num_steps=T, rows_per_call=rows, noise=cfg.sample_noise,
                          noise_scale=cfg.sample_temperature, constraints=cfg.sample_constraints,
                          safety_gap=cfg.sample_safety_gap)
    sims = [int(s.is_sim.sum()) for s in scenes]
    print(f"NIVA rollout benchmark: {model_desc}, {model.num_parameters():,} parameters, device {device}"
          f"{' (' + torch.cuda.get_device_name(device) + ')' if gpu else ''}, torch threads {torch.get_num_threads()}")
    print(f"{B} scenarios (agents in the model batch {[len(s.agent_type) for s in scenes]}, sim agents {sims}, "
          f"map tokens {[len(s.map_type) for s in scenes]}), {R} rollouts x {T} steps; "
          f"n_map {cfg.n_map}, n_agent {cfg.n_agent}; rows per call {rows or 'all'}; load {loadavg()}")

    def run(opts):
        s = ClosedLoopSampler(model, opts)
        return lambda: s.sample(batch, seeds)

    def run_sequential(opts):
        """(c): every scenario alone, its rollouts one at a time (R = 1 per run, the batched run's draws)."""
        one = [collate([sc]).to(device) for sc in scenes]
        s = ClosedLoopSampler(model, opts)
        return lambda: [s.sample_sequential(b1, [seed]) for b1, seed in zip(one, seeds)]

    # (b) re-encodes [rows, N, T, n_map, D] tensors: chunk its rows so that they stay ~1 GB on a GPU (memory only)
    rows_b = rows if rows is not None else \
        max(1, (1 << 28) // max(1, N * (cfg.num_history + T) * cfg.n_map * cfg.d_model))

    timed(run(dataclasses.replace(base, num_steps=2)), device)  # warm-up (allocator, kernels)
    res: dict = {}
    # (a) and (c) alternate, so that a change in the box's load hits both; the medians are compared
    runs_a, runs_c = [], []
    run_a, run_c = run(base), run_sequential(base)
    for _ in range(max(1, args.repeats)):
        runs_a.append(timed(run_a, device))
        runs_c.append(timed(run_c, device))
    t_a, t_c = statistics.median(runs_a), statistics.median(runs_c)
    res["a_cached_batched"] = 1000.0 * t_a / B

    def spread(xs: list[float]) -> str:
        return f"  (runs: {', '.join(f'{1000 * x / B:.0f}' for x in xs)})" if len(xs) > 1 else ""

    print(f"(a) cached, batched        : {res['a_cached_batched']:10.1f} ms/scenario{spread(runs_a)}", flush=True)
    if rows is not None and rows < B * R:
        t_a1 = timed(run(dataclasses.replace(base, rows_per_call=None)), device)
        res["a_cached_batched_one_call"] = 1000.0 * t_a1 / B
        print(f"    (same, one call of {B * R} rows: {res['a_cached_batched_one_call']:.1f} ms/scenario)", flush=True)
    res["c_sequential"] = 1000.0 * t_c / B
    print(f"(c) rollouts one at a time : {res['c_sequential']:10.1f} ms/scenario{spread(runs_c)}", flush=True)
    if T_b < T:
        t_a_short = timed(run(dataclasses.replace(base, num_steps=T_b)), device)
    else:
        t_a_short = t_a
    t_b = timed(run(dataclasses.replace(base, num_steps=T_b, cached=False, rows_per_call=rows_b)), device)
    res["b_reencode"] = 1000.0 * t_b / B
    res["a_cached_batched_same_steps_as_b"] = 1000.0 * t_a_short / B
    label = f"{T_b} steps" + ("" if T_b == T else f" (a over the same {T_b} steps: {1000 * t_a_short / B:.1f} ms)")
    print(f"(b) re-encoding the past   : {res['b_reencode']:10.1f} ms/scenario for {label}", flush=True)
    sp_b = t_b / t_a_short
    sp_c = t_c / t_a
    bound = f"  [lower bound: first {T_b} steps]" if T_b < T else ""
    print(f"speed-up of (a) vs (b): {sp_b:6.2f}x  (target >= 5x){bound}")
    print(f"speed-up of (a) vs (c): {sp_c:6.2f}x  (target >= 10x)")

    grid = []
    if not args.no_grid:
        print("(a) at N_map x N_agent (ms/scenario):")
        for n_map in (64, 128, 256):
            for n_agent in (2, 5):
                opts = dataclasses.replace(base, n_map=n_map, n_agent=n_agent,
                                           rows_per_call=auto_rows_per_call(device, N, n_map, cfg.d_model))
                ms = 1000.0 * timed(run(opts), device) / B
                grid.append({"n_map": n_map, "n_agent": n_agent, "ms_per_scenario": ms})
                ref = f"   (paper, GPU: {PAPER_MS_128_5} ms)" if (n_map, n_agent) == (128, 5) else ""
                print(f"  N_map {n_map:3d}  N_agent {n_agent}: {ms:10.1f}{ref}", flush=True)

    doc = {
        "benchmark": "NIVA closed-loop sampler, ms per scenario for R rollouts x T steps",
        "ms_per_scenario": res["a_cached_batched"],
        "speedup_vs_reencode": sp_b,
        "speedup_vs_reencode_is_lower_bound": T_b < T,
        "reencode_steps": T_b,
        "speedup_vs_sequential": sp_c,
        "targets": {"speedup_vs_reencode": 5.0, "speedup_vs_sequential": 10.0},
        "modes_ms_per_scenario": res,
        "repeats": {"a_ms_per_scenario": [1000.0 * x / B for x in runs_a],
                    "c_ms_per_scenario": [1000.0 * x / B for x in runs_c], "statistic": "median"},
        "grid": grid,
        "rollouts": R, "steps": T, "scenarios": B,
        "scenario_agents": [len(s.agent_type) for s in scenes], "scenario_sim_agents": sims,
        "scenario_map_tokens": [len(s.map_type) for s in scenes],
        "scenario_ids": [s.scenario_id for s in scenes],
        "rows_per_call": rows, "rows_per_call_reencode": rows_b,
        "model": model_desc, "num_parameters": model.num_parameters(), "config": cfg.to_dict(),
        "machine": machine(device), "load_average_end": loadavg(), **git_state(ROOT).as_dict(),
        "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "paper_reference": {"ms_per_scenario_128_5": PAPER_MS_128_5, "note": "published GPU figure, not ours"},
    }
    from niva.atomic import atomic_write_text

    atomic_write_text(args.json, json.dumps(doc, indent=2) + "\n")
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
