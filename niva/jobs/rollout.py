"""``niva rollout`` as a function: a policy over a data set into ``OUT/rollouts/<scenario_id>.binproto`` (resumable).

The one rule this adds to :func:`niva.jobs.rollout_writer.run_rollouts`: a policy already built (a model loaded
once, its options checked) is handed over when everything runs in this process; worker processes (``workers`` > 1,
a distributed executor) build their own from the registry name.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from niva.executor import Executor
    from niva.jobs.rollout_writer import RolloutSummary
    from niva.sim.policy import Policy


def rollout(policy: str, data: str | os.PathLike | Iterable[str | os.PathLike], out: str | os.PathLike, *,
            built: "Policy | None" = None, policy_kwargs: Mapping[str, Any] | None = None, num_rollouts: int = 32,
            seed: int = 0, workers: int = 1, max_scenarios: int | None = None, batch_size: int = 8,
            skip_corrupt: bool = False, progress: bool = True,
            executor: "Executor | None" = None) -> "RolloutSummary":
    """Roll the registry policy ``policy`` (built with ``policy_kwargs``) out on ``data`` into ``out/rollouts/``;
    ``built``: that policy already built (``niva.sim.registry.get_policy``). Raises ``RunConfigMismatch`` when
    ``out`` holds rollouts of other settings."""
    from niva.jobs.rollout_writer import run_rollouts

    in_process = workers <= 1 and not (executor is not None and executor.distributed)
    return run_rollouts(built if built is not None and in_process else policy, data, out, num_rollouts=num_rollouts,
                        seed=seed, workers=workers, max_scenarios=max_scenarios, batch_size=batch_size,
                        policy_kwargs=dict(policy_kwargs or {}), skip_corrupt=skip_corrupt, progress=progress,
                        executor=executor)
