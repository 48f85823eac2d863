"""The two reference policies of every leaderboard table.

``constant-velocity``: the leaderboard's "linear extrapolation", as the official sim-agents tutorial builds it:
each agent keeps its last displacement (step 10 minus step 9, in x, y, z; zero when step 9 is invalid) and its
step-10 heading. Deterministic, so all rollouts agree unless ``noise_std`` > 0 adds per-step Gaussian noise to the
x/y displacement (drawn per scenario from its own seed).

``log-replay``: the recorded future repeated in every rollout, an upper reference that is NOT closed-loop (it
reads the log). Invalid future steps are filled as the official oracle ``converters.scenario_to_joint_scene``
does: the logged values are copied whatever their validity (WOMD stores 0 for an invalid position), so its scores
match the package's own log-vs-log numbers. ``invalid="hold"`` instead holds the last valid state (not official).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from niva.data.scenario import CURRENT_TIME_INDEX
from niva.sim.batch import SimBatch
from niva.sim.policy import Policy, StepObservation


class ConstantVelocityPolicy(Policy):
    name = "constant-velocity"

    def __init__(self, noise_std: float = 0.0):
        if noise_std < 0:
            raise ValueError(f"noise_std must be >= 0, got {noise_std}")
        self.noise_std = float(noise_std)

    def start(self, batch: SimBatch, num_rollouts: int, seeds: np.ndarray) -> dict[str, Any]:
        hist = batch.history
        now = CURRENT_TIME_INDEX
        both = batch.history_valid[:, :, now] & batch.history_valid[:, :, now - 1]
        delta = np.where(both[..., None], hist[:, :, now, :3] - hist[:, :, now - 1, :3], 0.0)
        rngs = [np.random.default_rng(int(s)) for s in seeds] if self.noise_std > 0 else None
        counts = [batch.num_agents(b) for b in range(batch.batch_size)]
        return {"delta": delta.astype(np.float32), "rngs": rngs, "rollouts": num_rollouts, "counts": counts}

    def step(self, state: dict[str, Any], t: int, obs: StepObservation) -> tuple[np.ndarray, dict[str, Any]]:
        last = obs.past[:, :, :, -1, :]
        nxt = last.copy()
        nxt[..., :3] += state["delta"][:, None, :, :]
        if state["rngs"] is not None:
            r = state["rollouts"]
            for b, (rng, k) in enumerate(zip(state["rngs"], state["counts"])):
                # Shape from this scenario alone (its own agent count), never the batch's padding: batching-proof.
                nxt[b, :, :k, :2] += rng.normal(0.0, self.noise_std, size=(r, k, 2)).astype(np.float32)
        return nxt, state

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), "noise_std": self.noise_std}


class LogReplayPolicy(Policy):
    name = "log-replay"
    uses_logged_future = True

    def __init__(self, invalid: str = "log"):
        if invalid not in ("log", "hold"):
            raise ValueError(f"invalid must be 'log' (the official oracle's copy) or 'hold', got {invalid!r}")
        self.invalid = invalid

    def start(self, batch: SimBatch, num_rollouts: int, seeds: np.ndarray) -> np.ndarray:
        if batch.logged_future is None or batch.logged_future_valid is None:
            raise RuntimeError("log-replay needs the logged future (the runner attaches it for uses_logged_future)")
        future = batch.logged_future.copy()
        if self.invalid == "hold":
            last = batch.history[:, :, CURRENT_TIME_INDEX, :].copy()  # sim agents are valid at step 10
            for t in range(future.shape[2]):
                ok = batch.logged_future_valid[:, :, t]
                last = np.where(ok[..., None], future[:, :, t, :], last)
                future[:, :, t, :] = last
        return future

    def step(self, state: np.ndarray, t: int, obs: StepObservation) -> tuple[np.ndarray, np.ndarray]:
        r = obs.past.shape[1]
        return np.repeat(state[:, None, :, t, :], r, axis=1), state

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), "invalid": self.invalid}
