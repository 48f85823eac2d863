"""The fast WOSAC metric engine: the official ``metric_features`` + ``metrics`` re-implemented in PyTorch.

Batched over scenarios (padding), CPU or CUDA, no TensorFlow. Held to the official numbers by
``tests/wosac/test_fast_*.py`` and ``bench/bench_metrics.py``; the official engine stays the reference for anything
submitted or published. Entry points: ``score_scenarios`` (protos in, official per-scenario dicts out) and
``parity.compare`` (largest per-field differences between two engines' rows).
"""

from niva.wosac.fast.parity import compare
from niva.wosac.fast.prepare import FastInputError, prepare
from niva.wosac.fast.scoring import METRIC_FIELDS, score_prepared, score_scenarios

__all__ = ["FastInputError", "METRIC_FIELDS", "compare", "prepare", "score_prepared", "score_scenarios"]
