"""The closed 10 Hz loop: any policy over one batch of scenarios, each step fed the simulated past.

:func:`simulate_batch` is the one loop every rollout goes through (the resumable rollout job
:mod:`niva.jobs.rollout_writer`, the controllability study, the benchmarks); it writes no files.
"""

from __future__ import annotations

import numpy as np

from niva.sim.batch import NUM_HISTORY_STEPS, TOTAL_STEPS, SignalSchedule, SimBatch, signal_schedule
from niva.sim.policy import Policy, StepObservation
from niva.sim.rollouts import NUM_FUTURE_STEPS, Rollouts


def _read_only(a: np.ndarray) -> np.ndarray:
    v = a.view()
    v.flags.writeable = False
    return v


def simulate_batch(policy: Policy, batch: SimBatch, num_rollouts: int,
                   signals: SignalSchedule | None = None) -> list[Rollouts]:
    """Run the closed loop for one batch: 80 steps, each fed the simulated past of every agent.

    ``signals`` (from :func:`signal_schedule` of the full scenarios) supplies each step's logged signal states;
    without it only the history's signal states exist, so the future steps get None.

    The buffer beyond the current step is NaN, so nothing from the future exists to be read, and the views handed
    to the policy are read-only (a policy cannot rewrite history).
    """
    b, n = batch.batch_size, batch.max_agents
    past = np.full((b, num_rollouts, n, TOTAL_STEPS, 4), np.nan, np.float32)
    past[:, :, :, :NUM_HISTORY_STEPS] = batch.history[:, None]
    past_valid = np.ones((b, n, TOTAL_STEPS), bool)
    past_valid[:, :, :NUM_HISTORY_STEPS] = batch.history_valid
    signals = signals if signals is not None else signal_schedule(batch.scenarios)
    state = policy.start(batch, num_rollouts, batch.seeds.copy())
    for t in range(NUM_FUTURE_STEPS):
        step = NUM_HISTORY_STEPS + t
        obs = StepObservation(
            t=t,
            past=_read_only(past[:, :, :, :step]),
            past_valid=_read_only(past_valid[:, :, :step]),
            signal_state=signals.at(step),
        )
        nxt, state = policy.step(state, t, obs)
        nxt = np.asarray(nxt, dtype=np.float32)
        if nxt.shape != (b, num_rollouts, n, 4):
            raise ValueError(
                f"policy {policy.name} returned shape {nxt.shape} at step {t}, expected {(b, num_rollouts, n, 4)} "
                f"(batch, rollouts, agents, x/y/z/heading)"
            )
        past[:, :, :, step] = nxt
    out = []
    for i, sid in enumerate(batch.scenario_ids):
        k = batch.num_agents(i)
        out.append(Rollouts(scenario_id=sid, object_id=batch.object_id[i, :k].copy(),
                            trajectory=past[i, :, :k, NUM_HISTORY_STEPS:].copy()))
    return out
