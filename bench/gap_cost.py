"""What the sampler's speed rules cost the vehicles: per rule, how often it caps a step, by how much, behind whom.

    python bench/gap_cost.py [--checkpoint models/niva_cpu.pt] [--max-scenarios 16] [--rollouts 8] [--out DIR]

Why: ``bench/gap_where.py`` reads the rollouts alone and calls a step *held* where the follower sits at the safety
gap; the gap's braking in time (``sample_gap_brake``, Gipps' safe speed) caps followers well before that, so a
rollout that is never "held" may still have been slowed by the rule all along. This script rolls the NIVA policy
out (the harness's own runner, ``niva.jobs.rollout_writer.run_rollouts``) with the two speed rules of
``ClosedLoopSampler`` - ``_keep_gap`` (the safety gap and its braking) and ``_stop_at_red`` (the red-light rule) -
wrapped, and for every simulated vehicle step compares the longitudinal step before and after each: the share of
vehicle steps each rule caps, the speed it takes away (m/s per capped step, and its shares), and for the gap the split
by the leader (same way within 20 degrees or not; standing below 0.5 m/s or moving) and by the bumper gap. The
rollouts it writes are ordinary ones (``--out``), so the other ``*_where.py`` scripts read them too.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import math
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

GAP_BINS = ((0.0, 5.0), (5.0, 10.0), (10.0, 20.0), (20.0, 60.0))  # m, bumper gap to the leader
SAME_WAY = math.radians(20.0)
STANDS = 0.5  # m/s


def account(stats: dict, rule: str, before: torch.Tensor, after: torch.Tensor, vehicle: torch.Tensor,
            dt: float = 0.1, lead_heading: torch.Tensor | None = None, lead_speed: torch.Tensor | None = None,
            gap: torch.Tensor | None = None) -> None:
    """Add one step of one rule to ``stats``: ``before`` / ``after`` [BR, N, 4] actions around the rule,
    ``vehicle`` [BR, N] the simulated vehicles; with the leader's relative heading (rad), speed (m/s) and bumper
    gap (m) [BR, N], the gap rule's split by leader and gap."""
    lost = (before[..., 0] - after[..., 0]).clamp(min=0.0) / dt  # m/s taken from this step
    capped = vehicle & (lost > 1e-6)
    stats[f"{rule}/vehicle steps"] += float(vehicle.sum())
    stats[f"{rule}/capped steps"] += float(capped.sum())
    stats[f"{rule}/lost"] += float(lost[capped].sum())
    if lead_heading is None:
        return
    for way, m_way in (("same way", lead_heading.abs() < SAME_WAY), ("other way", lead_heading.abs() >= SAME_WAY)):
        for move, m_move in (("stands", lead_speed < STANDS), ("moves", lead_speed >= STANDS)):
            m = capped & m_way & m_move
            stats[f"{rule}/leader {way}, {move}/lost"] += float(lost[m].sum())
            stats[f"{rule}/leader {way}, {move}/capped steps"] += float(m.sum())
    for lo, hi in GAP_BINS:
        m = capped & (gap >= lo) & (gap < hi)
        stats[f"{rule}/gap {lo:.0f}-{hi:.0f} m/lost"] += float(lost[m].sum())
        stats[f"{rule}/gap {lo:.0f}-{hi:.0f} m/capped steps"] += float(m.sum())


@contextlib.contextmanager
def instrumented(stats: dict):
    """``ClosedLoopSampler._keep_gap`` and ``_stop_at_red`` wrapped to :func:`account` every call (restored on
    exit)."""
    from niva.data.scenario import AgentType
    from niva.sim.sampler import ClosedLoopSampler

    keep_gap, stop_at_red = ClosedLoopSampler._keep_gap, ClosedLoopSampler._stop_at_red

    def _vehicles(state):
        return (state.batch.agent_type == AgentType.VEHICLE) & state.simulated

    def gap_spy(self, state, action):
        out = keep_gap(self, state, action)
        has, gap, j = self._leaders(state)  # the rule's own leaders
        h = state.last_pose[..., 3]
        rel = torch.remainder(h.gather(1, j) - h + math.pi, 2 * math.pi) - math.pi
        dt = self.model.cfg.dt
        account(stats, "safety gap", action, out, _vehicles(state) & has, dt, rel,
                state.last_dx.gather(1, j) / dt, gap)
        return out

    def red_spy(self, state, action):
        out = stop_at_red(self, state, action)
        account(stats, "red light", action, out, _vehicles(state), self.model.cfg.dt)
        return out

    ClosedLoopSampler._keep_gap, ClosedLoopSampler._stop_at_red = gap_spy, red_spy
    try:
        yield stats
    finally:
        ClosedLoopSampler._keep_gap, ClosedLoopSampler._stop_at_red = keep_gap, stop_at_red


def report(stats: dict) -> list[str]:
    """The printed lines of ``stats``: per rule the capped share and the speed taken, then the gap's splits."""
    lines = []
    for rule in ("safety gap", "red light"):
        steps, capped, lost = (stats.get(f"{rule}/{k}", 0.0) for k in ("vehicle steps", "capped steps", "lost"))
        if not steps:
            continue
        scope = "vehicle steps with a leader" if rule == "safety gap" else "vehicle steps"
        lines.append(f"{rule}: caps {capped / steps:.3f} of the {steps:.0f} {scope}, "
                     f"{lost / max(capped, 1.0):.2f} m/s per capped step (each cut carries on: the model's next "
                     f"step changes the capped one)")
        parts = sorted({k.split("/")[1] for k in stats if k.startswith(f"{rule}/") and k.count("/") == 2})
        for part in parts:
            share = stats[f"{rule}/{part}/lost"] / lost if lost else 0.0
            lines.append(f"  {part:28s} {share:.3f} of the speed taken, {stats[f'{rule}/{part}/capped steps']:.0f} "
                         f"capped steps")
    return lines


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", default=str(ROOT / "models/niva_cpu.pt"))
    ap.add_argument("--data", default=str(ROOT / "data/synth/validation/*.tfrecord-*"))
    ap.add_argument("--max-scenarios", type=int, default=16)
    ap.add_argument("--rollouts", type=int, default=8)
    ap.add_argument("--out", type=Path, default=None, help="where the rollouts go (default: a temporary folder)")
    args = ap.parse_args()
    import glob

    from niva.jobs.rollout_writer import run_rollouts

    stats: dict = collections.defaultdict(float)
    with contextlib.ExitStack() as stack:
        out = args.out or Path(stack.enter_context(tempfile.TemporaryDirectory()))
        with instrumented(stats):
            run_rollouts("niva", sorted(glob.glob(args.data)), out, num_rollouts=args.rollouts,
                         max_scenarios=args.max_scenarios, policy_kwargs={"checkpoint": args.checkpoint},
                         progress=False)
    print(f"{args.max_scenarios} scenarios x {args.rollouts} rollouts, {args.checkpoint}")
    print("\n".join(report(stats)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
