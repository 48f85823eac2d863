"""Official WOSAC scoring of one scenario, and a pool of spawned worker processes that do it in parallel.

Why spawned workers: the official metric is eager TensorFlow (seconds to a minute per scenario); TensorFlow must not
share a process with PyTorch threads, and it costs ~5-8 s to import. So the parent never imports TensorFlow: each
worker imports it once (``TF_CPP_MIN_LOG_LEVEL=3``) and scores many scenarios. Tasks carry the serialized scenario
and the rollout file path, results come back as plain dicts (the per-scenario contract of docs/ARCHITECTURE.md).

The traffic-light guard: the red-light feature crashed older package versions on scenarios without surface-street
lanes (and can still raise on malformed signal states). Such scenarios are scored as "no violation" - the same
value the package itself substitutes when lanes or signals are missing - and flagged per scenario
(``tl_guard_applied`` + ``tl_guard_reason``) so every report can say how many were affected.
"""

from __future__ import annotations

import contextlib
import os
import time
from concurrent.futures import Future
from typing import Any

from niva.errors import NivaError
from niva.procs import watch_parent
from niva.wosac.aggregate import METRIC_FIELDS

TL_GUARD_NO_LANES = "no surface-street lanes"
TL_GUARD_NO_SIGNALS = "no traffic-signal states"


class ScenarioScoringError(RuntimeError, NivaError):
    """Scoring one scenario failed; the message names the scenario and the rollout file (picklable)."""


def tl_guard_reason_from_map(scenario) -> str | None:
    """The cases in which the package scores the red-light feature as 'no violation' without computing it."""
    from waymo_open_dataset.protos import map_pb2

    has_lane = any(
        f.HasField("lane") and f.lane.type == map_pb2.LaneCenter.TYPE_SURFACE_STREET for f in scenario.map_features
    )
    if not has_lane:
        return TL_GUARD_NO_LANES
    if not scenario.dynamic_map_states:
        return TL_GUARD_NO_SIGNALS
    return None


# Set by the guarded red-light function while one scenario is scored (one scenario at a time per process).
_TL_EXCEPTIONS: list[str] = []


def install_tl_guard() -> None:
    """Wrap the package's red-light feature so a crash yields 'no violation' (all False) and is recorded."""
    import tensorflow as tf
    from waymo_open_dataset.wdl_limited.sim_agents_metrics import metric_features, traffic_light_features

    original = getattr(traffic_light_features.compute_red_light_violation, "__wrapped__", None)
    if original is not None:
        return  # already installed in this process
    original = traffic_light_features.compute_red_light_violation

    def guarded(**kwargs: Any):
        try:
            return original(**kwargs)
        except Exception as exc:  # noqa: BLE001 - any failure of this one feature is scored as "no violation"
            _TL_EXCEPTIONS.append(f"red-light feature raised {type(exc).__name__}: {exc}"[:300])
            n_eval = int(tf.reduce_sum(tf.cast(kwargs["evaluated_object_mask"], tf.int32)))
            return tf.zeros((n_eval, kwargs["valid"].shape[1]), dtype=tf.bool)

    guarded.__wrapped__ = original  # type: ignore[attr-defined]
    traffic_light_features.compute_red_light_violation = guarded
    # metric_features calls it through the module attribute, so patching the module is enough.
    assert metric_features.traffic_light_features is traffic_light_features


def score_scenario(scenario, rollouts, config, validate: bool = True) -> dict[str, Any]:
    """Official ``SimAgentMetrics`` of one scenario as a dict (every field + scenario_id + the TL-guard flag).

    Imports TensorFlow: call it in a worker process (or a process that may hold TensorFlow).
    """
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
    from waymo_open_dataset.utils.sim_agents import submission_specs
    from waymo_open_dataset.wdl_limited.sim_agents_metrics import metrics

    install_tl_guard()
    if rollouts.scenario_id != scenario.scenario_id:
        raise ScenarioScoringError(
            f"rollouts are for scenario {rollouts.scenario_id!r}, not {scenario.scenario_id!r}"
        )
    if validate:
        try:
            submission_specs.validate_scenario_rollouts(rollouts, scenario)
        except ValueError as exc:
            raise ScenarioScoringError(f"scenario {scenario.scenario_id}: invalid rollouts: {exc}") from None
    _TL_EXCEPTIONS.clear()
    start, cpu_start = time.perf_counter(), time.process_time()
    result = metrics.compute_scenario_metrics_for_bundle(config, scenario, rollouts)
    seconds, cpu_seconds = time.perf_counter() - start, time.process_time() - cpu_start
    reason = _TL_EXCEPTIONS[0] if _TL_EXCEPTIONS else tl_guard_reason_from_map(scenario)
    record: dict[str, Any] = {"scenario_id": scenario.scenario_id}
    record.update({name: float(getattr(result, name)) for name in METRIC_FIELDS})
    record["tl_guard_applied"] = reason is not None
    record["tl_guard_reason"] = reason
    record["score_seconds"] = seconds  # wall time; on a busy machine this exceeds the CPU time below
    record["score_cpu_seconds"] = cpu_seconds
    return record


# ---------------------------------------------------------------------------------------------- worker process
_WORKER_CONFIG = None


@contextlib.contextmanager
def _quiet_stderr_fd():
    """Silence fd 2 while TensorFlow loads: its C++ start-up lines ignore TF_CPP_MIN_LOG_LEVEL (absl pre-init)."""
    saved = os.dup(2)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)


def _worker_init(config_name_or_path: str, intra_op_threads: int, parent_pid: int) -> None:
    """Load TensorFlow and the config once per worker; first of all, end with the job that started the worker
    (an orphaned worker would hold ~0.9 GB of TensorFlow forever after a ``kill -9`` of ``niva evaluate``)."""
    watch_parent(parent_pid)
    load_worker(config_name_or_path, intra_op_threads)


def load_worker(config_name_or_path: str, intra_op_threads: int = 1) -> None:
    """What a scoring worker needs before its first scenario: TensorFlow (quietly), its thread counts, the config
    and the traffic-light guard. The local pool's initializer calls it; on a Dask worker it runs once per process
    (``niva.executor`` runs it before the process's first scoring task)."""
    global _WORKER_CONFIG
    os.environ["TF_CPP_MIN_LOG_LEVEL"] = "3"
    with _quiet_stderr_fd():  # import errors still surface as Python exceptions
        import tensorflow as tf
        from waymo_open_dataset.wdl_limited.sim_agents_metrics import metrics  # noqa: F401 - loads TFP too

    from niva.wosac.config import load_metrics_config

    try:
        tf.config.threading.set_intra_op_parallelism_threads(intra_op_threads)
        tf.config.threading.set_inter_op_parallelism_threads(1)
    except RuntimeError:
        pass  # already initialised
    _WORKER_CONFIG = load_metrics_config(config_name_or_path)
    install_tl_guard()


def _worker_score(scenario_bytes: bytes, rollout_path: str, config=None) -> dict[str, Any]:
    """Score one scenario in a worker, with ``config`` (default: the one the worker was started with)."""
    from waymo_open_dataset.protos import scenario_pb2

    from niva.wosac.submission import read_scenario_rollouts

    scenario = scenario_pb2.Scenario.FromString(scenario_bytes)
    try:
        rollouts = read_scenario_rollouts(rollout_path)
    except Exception as exc:  # noqa: BLE001 - a corrupt file must name itself
        raise ScenarioScoringError(f"scenario {scenario.scenario_id}: {exc}") from None
    try:
        record = score_scenario(scenario, rollouts, _WORKER_CONFIG if config is None else config)
    except ScenarioScoringError as exc:
        raise ScenarioScoringError(f"{rollout_path}: {exc}") from None
    except Exception as exc:  # noqa: BLE001 - report which scenario broke the official code
        raise ScenarioScoringError(
            f"{rollout_path}: scenario {scenario.scenario_id}: official metric raised {type(exc).__name__}: {exc}"
        ) from None
    record["worker_pid"] = os.getpid()
    return record


class OfficialScorerPool:
    """``with OfficialScorerPool(config, workers) as pool: fut = pool.submit(scenario_bytes, rollout_path)``.

    One scenario per task, its bytes in the task: this machine's spawned pool (``niva.executor.LocalPool``). A Dask
    cluster scores groups of scenarios by reference instead (``niva.wosac.scoring``)."""

    def __init__(self, config: str | os.PathLike, workers: int = 1):
        from niva.executor import LocalPool

        self.workers = max(1, int(workers))
        threads = max(1, (os.cpu_count() or 1) // self.workers)
        self._pool = LocalPool(self.workers, _worker_init, (str(config), threads, os.getpid()))
        self._executor = self._pool._executor  # the ProcessPoolExecutor itself (tests check its initializer)

    def submit(self, scenario_bytes: bytes, rollout_path: str | os.PathLike) -> Future:
        return self._pool.submit(_worker_score, scenario_bytes, str(rollout_path))

    def close(self, cancel: bool = False) -> None:
        """``cancel``: drop queued work and terminate the workers now (finished scenarios are already saved);
        otherwise wait for them to finish."""
        self._pool.close(cancel=cancel)

    def __enter__(self) -> "OfficialScorerPool":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(cancel=exc_type is not None)
