"""Rollouts for the scoring tests (official submission protos) on ``scenario_builder.scoring_scenario`` scenes."""

from __future__ import annotations

import numpy as np
from scenario_builder import CURRENT, NUM_FUTURE, STEP_S
from waymo_open_dataset.protos import scenario_pb2, sim_agents_submission_pb2

N_ROLLOUTS = 32


def sim_agent_indices(scenario: scenario_pb2.Scenario) -> list[int]:
    return [i for i, tr in enumerate(scenario.tracks) if tr.states[CURRENT].valid]


def constant_velocity_rollouts(
    scenario: scenario_pb2.Scenario, n_rollouts: int = N_ROLLOUTS, speed_jitter: float = 0.0, seed: int = 0
) -> sim_agents_submission_pb2.ScenarioRollouts:
    """Constant speed and heading from the last history step (the leaderboard's linear extrapolation).

    ``speed_jitter`` (relative, per rollout and agent) makes the 32 rollouts differ, as a stochastic policy's do.
    """
    rng = np.random.default_rng(seed)
    out = sim_agents_submission_pb2.ScenarioRollouts(scenario_id=scenario.scenario_id)
    steps = np.arange(1, NUM_FUTURE + 1) * STEP_S
    for _ in range(n_rollouts):
        js = out.joint_scenes.add()
        for i in sim_agent_indices(scenario):
            tr = scenario.tracks[i]
            st = tr.states[CURRENT]
            factor = 1.0 + speed_jitter * float(rng.standard_normal())
            vx, vy = st.velocity_x * factor, st.velocity_y * factor
            js.simulated_trajectories.add(
                object_id=tr.id,
                center_x=(st.center_x + vx * steps).tolist(),
                center_y=(st.center_y + vy * steps).tolist(),
                center_z=[st.center_z] * NUM_FUTURE,
                heading=[st.heading] * NUM_FUTURE,
            )
    return out
