"""The policy interface: batched over scenarios and rollouts, closed-loop, seeded, with policy-held state.

The runner (``niva.sim.runner.simulate_batch``) owns the 10 Hz loop. A policy never gets the data set, only:

1. ``start(batch, num_rollouts, seeds) -> state``: once per batch, with the history-only :class:`SimBatch` and one
   seed per scenario (``batch.seeds`` as given by the runner). Draw every random number of scenario ``b`` from a
   generator seeded with ``seeds[b]`` (e.g. ``np.random.default_rng(seeds[b])`` or a ``torch.Generator``), in
   shapes that depend on that scenario alone (its own agent count ``batch.num_agents(b)``, never the padded ``N``),
   so the rollouts do not depend on batching or workers. Keep anything you like in ``state`` (a key/value cache,
   style and intention draws, noise vectors, tensors on a GPU).
2. ``step(state, t, obs) -> (next_xyzh, state)`` for t = 0..79: ``obs.past`` holds steps 0..10+t of every agent's
   simulation (the history, then the policy's own earlier outputs fed back by the runner); ``obs.signal_state``
   the traffic-signal states of the step being simulated (absolute step 11+t) where the data has them. Return the
   next ``x, y, z, heading`` of every agent of every rollout, float [B, R, N, 4]; padding rows are ignored.

Nothing of step t+1 or later is reachable from ``obs`` or the batch (tests check it), except for policies that set
``uses_logged_future`` (the log-replay oracle), which the harness marks as not closed-loop compliant.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from niva.sim.batch import SimBatch


@dataclass(frozen=True, eq=False)
class StepObservation:
    """What a policy sees when it simulates future step ``t`` (absolute step ``11 + t``)."""

    t: int
    past: np.ndarray  # float32 [B, R, N, 11 + t, 4], read-only: history + simulated steps before t
    past_valid: np.ndarray  # bool [B, N, 11 + t], read-only: history validity, then True (simulated steps)
    signal_state: tuple[np.ndarray | None, ...]  # per scenario int8 [L] at step 11 + t, None if not in the data


class Policy(ABC):
    """A closed-loop simulator of all sim agents of a batch of scenarios (see the module docstring)."""

    name: ClassVar[str] = "policy"
    # True only for oracles that read the logged future (never submit such a policy to the leaderboard).
    uses_logged_future: ClassVar[bool] = False

    @property
    def num_parameters(self) -> int:
        """Learned parameters (reported in the submission metadata and the leaderboard); 0 for hand-made rules."""
        return 0

    @property
    def closed_loop_compliant(self) -> bool:
        return not self.uses_logged_future

    @abstractmethod
    def start(self, batch: SimBatch, num_rollouts: int, seeds: np.ndarray) -> Any:
        """Begin simulating ``batch`` with ``num_rollouts`` rollouts per scenario; return the policy's state."""

    @abstractmethod
    def step(self, state: Any, t: int, obs: StepObservation) -> tuple[np.ndarray, Any]:
        """Simulate future step ``t``: return (float [B, R, N, 4] next x, y, z, heading; the updated state)."""

    def describe(self) -> dict[str, Any]:
        """Provenance for run manifests and reports (override to add checkpoints, configs)."""
        return {"policy": self.name, "num_parameters": self.num_parameters,
                "closed_loop_compliant": self.closed_loop_compliant}
