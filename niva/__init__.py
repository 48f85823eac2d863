"""NIVA-Sim: the NIVA closed-loop probabilistic traffic simulator and a WOSAC benchmark harness.

Layers (data flows one way; each imports only those before it): the base modules at the package root (errors,
atomic writes, worker lifetime, executors, ...) -> ``niva.data`` (WOMD reading, features, synthetic generator) ->
``niva.model`` (NIVA modules) -> ``niva.sim`` (policies, the closed loop) -> ``niva.wosac`` (submission, metrics,
leaderboard) -> ``niva.jobs`` (the jobs: rollouts to files, data and checkpoints made when missing) -> ``niva.cli``.
Held by ``tests/base/test_layers.py``.
"""

__version__ = "0.1.0"
