"""Rollouts for the fast-metric parity tests (submission protos and arrays) on ``scenario_builder.parity_scenario``
scenes: constant velocity (optionally noisy), log replay, and deliberately bad ones."""

from __future__ import annotations

import numpy as np
from scenario_builder import CURRENT, NUM_FUTURE, STEP_S
from waymo_open_dataset.protos import sim_agents_submission_pb2


def _sim_tracks(scenario):
    return [t for t in scenario.tracks if t.states[CURRENT].valid]


def _arr(track, name):
    return np.array([getattr(st, name) for st in track.states], np.float64)


def rollouts_from_array(scenario, traj: np.ndarray) -> sim_agents_submission_pb2.ScenarioRollouts:
    """traj [R, N_sim, 80, 4] (sim agents in track order) -> ScenarioRollouts proto."""
    sims = _sim_tracks(scenario)
    scenes = []
    for r in range(traj.shape[0]):
        trajs = [sim_agents_submission_pb2.SimulatedTrajectory(
            object_id=t.id, center_x=traj[r, k, :, 0], center_y=traj[r, k, :, 1],
            center_z=traj[r, k, :, 2], heading=traj[r, k, :, 3]) for k, t in enumerate(sims)]
        scenes.append(sim_agents_submission_pb2.JointScene(simulated_trajectories=trajs))
    return sim_agents_submission_pb2.ScenarioRollouts(scenario_id=scenario.scenario_id, joint_scenes=scenes)


def constant_velocity(scenario, n_rollouts: int = 8, noise: float = 0.0, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    sims = _sim_tracks(scenario)
    out = np.zeros((n_rollouts, len(sims), NUM_FUTURE, 4))
    steps = np.arange(1, NUM_FUTURE + 1) * STEP_S
    for k, t in enumerate(sims):
        x, y, z, h = (_arr(t, n) for n in ("center_x", "center_y", "center_z", "heading"))
        vx, vy = (x[CURRENT] - x[CURRENT - 1]) / STEP_S, (y[CURRENT] - y[CURRENT - 1]) / STEP_S
        if not t.states[CURRENT - 1].valid:
            vx = vy = 0.0
        for r in range(n_rollouts):
            dv = rng.normal(0, noise, 2) if noise else np.zeros(2)
            walk = np.cumsum(rng.normal(0, noise * 0.05, (NUM_FUTURE, 2)), axis=0) if noise else 0.0
            out[r, k, :, 0] = x[CURRENT] + (vx + dv[0]) * steps + (walk[:, 0] if noise else 0)
            out[r, k, :, 1] = y[CURRENT] + (vy + dv[1]) * steps + (walk[:, 1] if noise else 0)
            out[r, k, :, 2] = z[CURRENT]
            out[r, k, :, 3] = h[CURRENT] + (rng.normal(0, noise * 0.02, NUM_FUTURE).cumsum() if noise else 0)
    return out


def log_replay(scenario, n_rollouts: int = 8) -> np.ndarray:
    sims = _sim_tracks(scenario)
    fut = np.stack([np.stack([_arr(t, n)[CURRENT + 1:] for n in ("center_x", "center_y", "center_z", "heading")], -1)
                    for t in sims])
    return np.repeat(fut[None], n_rollouts, axis=0)


def bad_rollouts(scenario, n_rollouts: int = 8, seed: int = 0) -> np.ndarray:
    """Collisions (everyone converges on one point), offroad drift, red-light running and wild headings."""
    rng = np.random.default_rng(seed)
    base = constant_velocity(scenario, n_rollouts)
    steps = np.arange(1, NUM_FUTURE + 1)[None, :] * STEP_S
    for r in range(n_rollouts):
        mode = r % 4
        if mode == 0:  # converge on the first agent's position at 4 s: collisions
            target = base[r, 0, 40, :2]
            frac = np.clip(steps / 4.0, 0, 1)[0]
            base[r, :, :, 0] += (target[0] - base[r, :, :, 0]) * frac
            base[r, :, :, 1] += (target[1] - base[r, :, :, 1]) * frac
        elif mode == 1:  # drift off the road
            base[r, :, :, 1] += rng.choice([-1, 1]) * 2.5 * steps
        elif mode == 2:  # run the red light fast along the lane
            base[r, :, :, 0] += 6.0 * steps
        else:  # erratic headings and jerky speeds
            base[r, :, :, 3] += rng.normal(0, 0.4, base.shape[2]).cumsum()
            base[r, :, :, 0] += rng.normal(0, 0.3, (base.shape[1], base.shape[2])).cumsum(-1)
    return base
