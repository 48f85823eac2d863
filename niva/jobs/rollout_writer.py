"""Roll a policy out over a data set into a rollout folder: batches, workers, executors, resume, timing.

Outputs, under ``OUT/rollouts/`` (the layout: :mod:`niva.wosac.rollout_folder`):
- ``<scenario_id>.binproto``: one validated ``ScenarioRollouts`` per scenario, written atomically. A rerun skips the
  scenarios whose file exists, so a killed job resumes where it stopped - after checking each such file against
  the length and crc32 its timing line recorded (files without them are parsed instead): a damaged file (cut by a
  full disk, a failed copy) is deleted and redone, with a warning naming it
  (:func:`~niva.wosac.rollout_folder.verify_finished_rollouts`).
- ``_timing.jsonl``: one line per simulated scenario (``ms`` = policy wall time per scenario of its batch; ``bytes``
  and ``crc32`` of the file written). Under a distributed executor each worker process appends to its own
  ``_timing.parts/<host>-<pid>.jsonl`` instead (one writer per file, so shared storage such as NFS, where appends
  from several machines may interleave, is safe); :func:`~niva.wosac.rollout_folder.read_timing` reads both.
- ``_run.json``: policy, its settings, seed and rollout count; a rerun with other settings into the same folder is
  refused (it would mix two policies' rollouts).

Why in the jobs layer: it drives the closed loop (:func:`niva.sim.runner.simulate_batch`) and writes submission
files (:mod:`niva.wosac.submission`), so it sits above both.

Determinism: scenario ``s`` gets the seed ``scenario_seed(seed, s)``; with a policy that draws per scenario from it,
the files are byte-identical whatever ``batch_size``, ``workers`` and the executor are.

Executors (:mod:`niva.executor`): the shard is the unit of work in this process (one worker) and in spawned local
processes (``workers``); on a Dask cluster (``executor=DaskExecutor(...)``) a task is up to ``DASK_TASK_SCENARIOS``
consecutive records of a shard (found from the framing alone, so a 150-shard WOMD split is not 150 tasks at most),
which the worker reads itself, writing its files into the job folder (shared storage) and returning only counts. A
Dask task whose worker dies is rerun elsewhere; it skips the files its first run finished (they were renamed into
place whole) and redoes the rest, so nothing is lost or written twice; a task that fails for good is listed in
``failed`` with its shard and records.
"""

from __future__ import annotations

import json
import logging
import multiprocessing
import os
import time
from collections.abc import Iterable, Sequence
from concurrent.futures import as_completed
from dataclasses import dataclass, field
from multiprocessing.managers import SyncManager
from pathlib import Path
from typing import Any

from niva.data.tfrecord import SkipTally
from niva.errors import NivaError
from niva.executor import Executor, LocalExecutor, TaskFailed
from niva.procs import watch_parent
from niva.sim.batch import build_batch, scenario_seed, signal_schedule
from niva.sim.policy import Policy
from niva.sim.runner import simulate_batch
from niva.wosac.rollout_folder import (
    RUN_FILE,
    TIMING_FILE,
    TIMING_PARTS,
    file_digest,
    rollouts_dir,
    verify_finished_rollouts,
)

log = logging.getLogger(__name__)

DASK_TASK_SCENARIOS = 32  # a distributed rollout task: up to this many consecutive scenarios of one shard


class RunConfigMismatch(RuntimeError, NivaError):
    """The output folder already holds rollouts made with other settings."""


@dataclass(frozen=True)
class PolicySpec:
    """How a worker process builds the policy (a name + kwargs for the registry, or a picklable instance)."""

    name: str
    kwargs: dict[str, Any] = field(default_factory=dict)
    instance: Policy | None = None

    def build(self) -> Policy:
        if self.instance is not None:
            return self.instance
        from niva.sim.registry import get_policy

        return get_policy(self.name, **self.kwargs)

    def cache_key(self) -> str | None:
        """Workers build a named policy once and reuse it for every shard (a model loads once per process).

        A keyword that names a file (a checkpoint) keys by its size and mtime too: a long-lived Dask worker serving
        several jobs rebuilds the policy when the checkpoint at that path was replaced."""
        if self.instance is not None:
            return None
        files = {}
        for name, value in self.kwargs.items():
            if isinstance(value, (str, os.PathLike)) and os.path.isfile(value):
                st = os.stat(value)
                files[name] = [st.st_size, st.st_mtime_ns]
        return json.dumps([self.name, self.kwargs, files], sort_keys=True, default=str)

    def absolute(self) -> "PolicySpec":
        """The same spec with relative file paths among its keywords made absolute (a Dask worker may run in
        another working directory)."""
        if self.instance is not None:
            return self
        def is_path(v) -> bool:  # a checkpoint-like file, not a word such as "cpu" that a file happens to match
            return isinstance(v, (str, os.PathLike)) and os.path.isfile(v) and (
                os.sep in str(v) or "." in os.path.basename(str(v)))

        kwargs = {k: os.path.abspath(v) if is_path(v) else v for k, v in self.kwargs.items()}
        return PolicySpec(name=self.name, kwargs=kwargs)


@dataclass
class RolloutSummary:
    out_dir: Path
    simulated: int = 0
    skipped: int = 0
    failed: list[str] = field(default_factory=list)
    damaged: list[str] = field(default_factory=list)  # "<file> is damaged (...): redoing it", one per damaged file
    corrupt: SkipTally = field(default_factory=SkipTally)  # input records skipped or lost with skip_corrupt
    scenario_ids: list[str] = field(default_factory=list)  # scenarios with a rollout file, in data order
    policy_seconds: float = 0.0
    wall_seconds: float = 0.0

    @property
    def ms_per_scenario(self) -> float:
        return 1000.0 * self.policy_seconds / self.simulated if self.simulated else float("nan")



def _append_line(path: Path, record: dict[str, Any]) -> None:
    # One write() of one line on an O_APPEND descriptor: lines from parallel workers never interleave.
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        os.write(fd, (json.dumps(record) + "\n").encode())
    finally:
        os.close(fd)


def _check_run_manifest(rdir: Path, manifest: dict[str, Any]) -> None:
    from niva.atomic import atomic_write_text

    path = rdir / RUN_FILE
    if path.exists():
        old = json.loads(path.read_text())
        keys = ("policy", "policy_settings", "seed", "num_rollouts")
        diff = {k: (old.get(k), manifest.get(k)) for k in keys if old.get(k) != manifest.get(k)}
        if diff:
            raise RunConfigMismatch(
                f"{rdir} already holds rollouts made with other settings "
                + ", ".join(f"{k}: {a!r} there vs {b!r} now" for k, (a, b) in diff.items())
                + "; choose another --out, or delete the folder to start over"
            )
        return
    rdir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(manifest, indent=2, sort_keys=True) + "\n")


def _shard_limits(paths: Sequence[Path], max_scenarios: int | None,
                  skip_corrupt: bool = False) -> list[tuple[Path, int | None]]:
    """(shard, at most this many leading records) so that the first ``max_scenarios`` scenarios are processed.

    With ``skip_corrupt`` a damaged region is passed over here as the reader will pass over it (no error twice)."""
    if max_scenarios is None:
        return [(p, None) for p in paths]
    from niva.data.tfrecord import iter_records

    out: list[tuple[Path, int | None]] = []
    left = int(max_scenarios)
    for p in paths:
        if left <= 0:
            break
        count = 0
        for _ in iter_records(p, verify=False, on_corrupt=(lambda err: None) if skip_corrupt else None):
            count += 1
            if count >= left:
                break
        out.append((p, count))
        left -= count
    return out


@dataclass(frozen=True)
class _ShardTask:
    path: str
    limit: int | None
    policy: PolicySpec
    rdir: str
    num_rollouts: int
    seed: int
    batch_size: int
    skip_corrupt: bool
    timing_parts: bool = False  # distributed: timing lines go to _timing.parts/<host>-<pid>.jsonl
    start_index: int = 0  # a part of the shard: its records from this index (at start_offset) up to limit
    start_offset: int = 0


_WORKER_POLICY: dict[str, Policy] = {}  # per process: a named policy (a model) is built once


def _run_shard(task: _ShardTask, progress=None) -> dict[str, Any]:
    """Simulate and write every missing scenario of one shard. Returns counts; progress(n_simulated, n_skipped)."""
    from niva.data.womd import iter_checked_scenarios
    from niva.wosac.submission import SubmissionError, export_rollouts, rollout_path

    key = task.policy.cache_key()
    policy = _WORKER_POLICY.get(key) if key else None
    if policy is None:
        policy = task.policy.build()
        if key:
            _WORKER_POLICY[key] = policy
    rdir = Path(task.rdir)
    timing = rdir / TIMING_FILE
    if task.timing_parts:
        from niva.atomic import HOST_TAG

        timing = rdir / TIMING_PARTS / f"{HOST_TAG}-{os.getpid()}.jsonl"
        timing.parent.mkdir(parents=True, exist_ok=True)
    result = {"simulated": 0, "skipped": 0, "failed": [], "policy_seconds": 0.0, "scenario_ids": [],
              "corrupt": SkipTally()}
    order: list[str] = []  # every scenario of the shard in data order; those that end with a file are reported
    pending: list = []
    pending_arrays: list = []  # the ScenarioArrays of pending, converted and validated as they were read
    done: set[str] = set()

    def flush() -> None:
        if not pending:
            return
        arrays = list(pending_arrays)
        seeds = [scenario_seed(task.seed, a.scenario_id) for a in arrays]
        batch = build_batch(arrays, seeds, include_future=policy.uses_logged_future)
        start = time.perf_counter()
        rollouts = simulate_batch(policy, batch, task.num_rollouts, signal_schedule(arrays))
        seconds = time.perf_counter() - start
        ms = 1000.0 * seconds / len(pending)
        result["policy_seconds"] += seconds
        for proto, ro in zip(pending, rollouts):
            t0 = time.perf_counter()
            try:
                written = export_rollouts(ro, proto, rdir, task.num_rollouts)
            except SubmissionError as exc:
                result["failed"].append(str(exc))
                continue
            size, crc = file_digest(written)  # what a resumed run checks before it trusts the file
            _append_line(timing, {
                "scenario_id": ro.scenario_id, "ms": round(ms, 3), "seconds": round(ms / 1000.0, 6),
                "export_ms": round(1000.0 * (time.perf_counter() - t0), 3), "batch_size": len(pending),
                "num_agents": ro.num_agents, "num_rollouts": task.num_rollouts, "policy": policy.name,
                "shard": os.path.basename(task.path), "pid": os.getpid(), "bytes": size, "crc32": crc,
                "written_at": round(time.time(), 6),
            })
            result["simulated"] += 1
            done.add(ro.scenario_id)
        if progress is not None:
            progress(len(pending), 0)
        pending.clear()
        pending_arrays.clear()

    def scenarios():  # the shard's valid scenarios among its first task.limit records (read no record past them)
        if task.limit == 0:
            return
        for index, proto, arrays in iter_checked_scenarios(task.path, task.skip_corrupt, result["corrupt"],
                                                           require_sim_agents=True, start_offset=task.start_offset,
                                                           start_index=task.start_index):
            if task.limit is not None and index >= task.limit:
                return
            yield proto, arrays
            if task.limit is not None and index + 1 >= task.limit:
                return

    for proto, arrays in scenarios():
        order.append(proto.scenario_id)
        if rollout_path(rdir, proto.scenario_id).exists():
            done.add(proto.scenario_id)
            result["skipped"] += 1
            if progress is not None:
                progress(0, 1)
            continue
        pending.append(proto)
        pending_arrays.append(arrays)
        if len(pending) >= task.batch_size:
            flush()
    flush()
    result["scenario_ids"] = [sid for sid in order if sid in done]
    return result


def _worker_init(threads: int, parent_pid: int) -> None:
    """End with the job (a killed job must not leave workers behind), and split the cores between workers before
    any policy imports PyTorch (which reads these at import)."""
    watch_parent(parent_pid)
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, str(threads))


def _run_shard_in_worker(task: _ShardTask, queue) -> dict[str, Any]:
    return _run_shard(task, progress=lambda s, k: queue.put((s, k)))


def run_rollouts(
    policy: str | Policy,
    data: str | os.PathLike | Iterable[str | os.PathLike],
    out_dir: str | os.PathLike,
    *,
    num_rollouts: int = 32,
    seed: int = 0,
    workers: int = 1,
    max_scenarios: int | None = None,
    batch_size: int = 8,
    policy_kwargs: dict[str, Any] | None = None,
    skip_corrupt: bool = False,
    progress: bool = True,
    executor: Executor | None = None,
    task_scenarios: int = DASK_TASK_SCENARIOS,
) -> RolloutSummary:
    """Roll ``policy`` out on every scenario of ``data`` (paths/globs of Scenario shards) into ``OUT/rollouts/``.

    ``policy`` is a registry name (built with ``policy_kwargs`` in every worker) or a :class:`Policy` instance
    (pickled to workers when ``workers`` > 1 or the executor is distributed). Workers split the work by shard.
    ``executor``: None or a :class:`~niva.executor.LocalExecutor` runs as always (``workers`` processes on this
    machine); a distributed one (:class:`~niva.executor.DaskExecutor`) sends the shards to the cluster in tasks of
    up to ``task_scenarios`` consecutive scenarios (a whole shard when it is GZIP or its framing is damaged;
    ``workers`` is then the cluster's business). Returns counts and timing; scenarios whose export failed
    validation, and shards whose task failed for good, are listed in ``failed`` (nothing is written for them).
    """
    from niva.data.womd import expand_paths
    from niva.progress import progress_bar

    if num_rollouts < 1:
        raise ValueError(f"num_rollouts must be >= 1, got {num_rollouts}")
    spec = PolicySpec(name=policy, kwargs=dict(policy_kwargs or {})) if isinstance(policy, str) else \
        PolicySpec(name=policy.name, instance=policy)
    built = spec.build()  # fail fast (unknown policy, bad kwargs) before any worker starts
    if spec.instance is None:
        spec = PolicySpec(name=spec.name, kwargs=spec.kwargs)
    from niva.atomic import remove_stale_temps

    distributed = executor is not None and executor.distributed
    rdir = rollouts_dir(out_dir)
    paths = expand_paths(data)
    _check_run_manifest(rdir, {
        "policy": built.name, "policy_settings": built.describe(), "seed": int(seed), "num_rollouts": num_rollouts,
        "data": [str(p) for p in paths],
    })
    remove_stale_temps(rdir)  # left by a writer killed mid-file in an earlier run (no worker of this run is up)
    damaged = verify_finished_rollouts(rdir, num_rollouts)  # before the workers: they skip what exists
    if distributed:  # workers may run elsewhere, in another working directory: ship absolute paths only
        spec, task_rdir = spec.absolute(), str(rdir.resolve())
        task_paths = [p.resolve() for p in paths]
    else:
        task_rdir, task_paths = str(rdir), paths
    limits = _shard_limits(task_paths, max_scenarios, skip_corrupt)
    tasks = [_ShardTask(str(p), limit, spec, task_rdir, num_rollouts, int(seed), max(1, batch_size), skip_corrupt,
                        timing_parts=distributed)
             for p, limit in limits]
    if distributed:
        tasks = split_shard_tasks(tasks, task_scenarios)
    summary = RolloutSummary(out_dir=rdir, damaged=damaged)
    started = time.perf_counter()
    bar = progress_bar(total=max_scenarios, desc=f"rollout {built.name}", unit="scenario", disable=not progress)

    def tick(simulated: int, skipped: int) -> None:
        bar.update(simulated + skipped)
        if skipped:
            bar.set_postfix(skipped=summary.skipped + skipped, refresh=False)

    results: dict[int, dict[str, Any]] = {}

    def merge(index: int, res: dict[str, Any]) -> None:
        results[index] = res
        summary.simulated += res["simulated"]
        summary.skipped += res["skipped"]
        summary.failed.extend(res["failed"])
        summary.corrupt.merge(res["corrupt"])
        summary.policy_seconds += res["policy_seconds"]

    try:
        if distributed:
            _run_distributed(executor, tasks, built.name, merge, tick)
        elif workers <= 1 or len(tasks) <= 1:
            key = spec.cache_key()
            if key:
                _WORKER_POLICY[key] = built
            try:
                for index, task in enumerate(tasks):
                    merge(index, _run_shard(task, progress=tick))
            finally:
                if key:
                    _WORKER_POLICY.pop(key, None)
        else:
            ctx = multiprocessing.get_context("spawn")
            manager = SyncManager(ctx=ctx)
            manager.start(watch_parent, (os.getpid(),))  # the queue's server process ends with the job too
            with manager:
                queue = manager.Queue()
                n_workers = min(workers, len(tasks))
                threads = max(1, (os.cpu_count() or 1) // n_workers)
                local = executor if executor is not None else LocalExecutor()
                with local.pool(n_workers, initializer=_worker_init, initargs=(threads, os.getpid()),
                                role="rollout", name=f"rollout-{built.name}") as pool:
                    futures = {pool.submit(_run_shard_in_worker, task, queue): i for i, task in enumerate(tasks)}
                    pending = set(futures)
                    while pending:
                        while not queue.empty():
                            tick(*queue.get())
                        done = {f for f in pending if f.done()}
                        for f in done:
                            merge(futures[f], f.result())
                        pending -= done
                        if pending:
                            time.sleep(0.05)
                    while not queue.empty():
                        tick(*queue.get())
                    for _ in as_completed(futures):
                        pass
    finally:
        bar.close()
    remove_stale_temps(rdir)  # every worker of this run is done: a temp file left now is a killed worker's
    summary.scenario_ids = [sid for i in sorted(results) for sid in results[i]["scenario_ids"]]
    summary.wall_seconds = time.perf_counter() - started
    return summary


def split_shard_tasks(tasks: list[_ShardTask], per_task: int) -> list[_ShardTask]:
    """Each shard's task cut into tasks of up to ``per_task`` consecutive records, in data order (so a cluster is
    not limited to one task per shard: a WOMD split has 150 shards of ~300 scenarios). The records' offsets come
    from the framing alone (:func:`niva.data.tfrecord.scan_record_offsets`); a GZIP shard or one whose framing is
    damaged stays one task, read with the usual corrupt-record rules."""
    from dataclasses import replace

    from niva.data.tfrecord import scan_record_offsets

    per_task = max(1, int(per_task))
    out: list[_ShardTask] = []
    for task in tasks:
        offsets = scan_record_offsets(task.path)
        stop = None if offsets is None else len(offsets) if task.limit is None else min(task.limit, len(offsets))
        if stop is None or stop <= per_task:
            out.append(task)
            continue
        for lo in range(0, stop, per_task):
            out.append(replace(task, start_index=lo, start_offset=offsets[lo], limit=min(lo + per_task, stop)))
    return out


def _failed_shard(task: _ShardTask, reason: str) -> dict[str, Any]:
    part = "" if not task.start_index and task.limit is None else \
        f" (records {task.start_index}-{task.limit - 1 if task.limit is not None else 'end'})"
    return {"simulated": 0, "skipped": 0, "failed": [f"shard {task.path}{part}: {reason}"], "policy_seconds": 0.0,
            "scenario_ids": [], "corrupt": SkipTally()}


def _run_distributed(executor: Executor, tasks: list[_ShardTask], policy_name: str, merge, tick) -> None:
    """Every (part of a) shard as one task on the cluster (``role="rollout"``: ``--resources`` sends them to GPU
    workers).

    The tasks return counts only: the rollout files are on the shared job folder already. A shard whose task failed
    for good (its code raised on every retry, or every worker that ran it died) is reported in ``failed``; losing
    the scheduler raises :class:`~niva.executor.ExecutorLost` (a rerun resumes from the files)."""
    pool = executor.pool(len(tasks), role="rollout", name=f"rollout-{policy_name}")
    try:
        futures = {pool.submit(_run_shard, task, label="its rollout task"): i for i, task in enumerate(tasks)}
        for future in as_completed(futures):
            index = futures[future]
            try:
                res = future.result()
            except TaskFailed as exc:
                res = _failed_shard(tasks[index], str(exc))
                log.error("%s", res["failed"][0])
            merge(index, res)
            tick(res["simulated"], res["skipped"])
    except BaseException:
        pool.close(cancel=True)
        raise
    pool.close()
