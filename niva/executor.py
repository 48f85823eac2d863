"""The one seam between a job and the processes that do its work: this machine's process pools, or a Dask cluster.

Why one seam: the rollout writer (``niva.jobs.rollout_writer``), both scoring engines (``niva.wosac.scoring``) and
every job above them (rollout, evaluate, eval-val, submit-test, the ablation cells) submit work the same way, so
running a 44k-scenario split on a cluster is a flag (``--executor dask --scheduler ADDRESS``), not a second code path
per job. It sits at the root of the package (the base layer) because the rollout writer and the scorer both use it.

- :class:`LocalExecutor` (``--executor local``, the default): today's spawned process pools on this machine,
  unchanged - each pool is a ``ProcessPoolExecutor`` (spawn context) whose initializer calls
  :func:`niva.procs.watch_parent`, so workers die with their job.
- :class:`DaskExecutor` (``--executor dask --scheduler tcp://host:8786`` or ``local:N``): a Dask ``distributed``
  client. ``local:N`` starts a ``LocalCluster`` of N single-threaded worker processes bound to 127.0.0.1 (no
  dashboard) for this job only; an address connects to a running scheduler (``dask scheduler`` + ``dask worker``,
  ``dask-jobqueue`` on SLURM/PBS, ``dask-kubernetes``: README "Running on a cluster"). Dask is imported only here,
  only when a Dask executor is built.

What goes through the scheduler is small on purpose: a task carries file paths and record indices (never scenario
bytes), and returns a small dict (counts, per-scenario metric records). The workers read the data and write the
rollout files themselves, atomically, into the job folder, which must therefore be on storage every worker sees
(paths are made absolute before they are shipped).

Failures: a task whose code raises is retried ``retries`` times (default 2). A worker that dies mid-task (SIGKILL,
the OOM killer, a lost node) is detected by the scheduler and its task is rerun on another worker, at most
``ALLOWED_FAILURES`` times (``distributed.scheduler.allowed-failures``; set on the scheduler for an external one,
e.g. ``DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES=2 dask scheduler``); past either bound the task's future fails
with :class:`TaskFailed`, which the jobs turn into a per-shard / per-scenario error in their summary. Losing the
scheduler raises :class:`ExecutorLost`: what finished is on disk, and rerunning the same command resumes.
"""

from __future__ import annotations

import concurrent.futures as cf
import itertools
import logging
import multiprocessing
import os
import re
import sys
import threading
import uuid
from collections.abc import Callable, Mapping
from typing import Any

from niva.errors import NivaError
from niva.procs import watch_parent

log = logging.getLogger(__name__)

EXECUTORS = ("local", "dask")
DEFAULT_RETRIES = 2  # a task that raises is rerun this many times before its error is reported
ALLOWED_FAILURES = 2  # workers that may die running one task before it is reported (local:N; an external scheduler
#                       reads its own distributed.scheduler.allowed-failures, Dask's default 3)
CONNECT_TIMEOUT_S = 30
ROLES = ("rollout", "score")  # what a task does: --resources applies to rollout tasks, --scoring-resources to scoring
_LOCAL = re.compile(r"^local:(\d+)$")


class ExecutorError(ValueError, NivaError):
    """A bad --executor / --scheduler / --resources value, or a scheduler that cannot be reached."""


class ExecutorLost(RuntimeError, NivaError):
    """The connection to the Dask scheduler was lost mid-job; finished work is on disk and a rerun resumes."""


class TaskFailed(RuntimeError):
    """One task failed for good: its code raised on every retry, or every worker that ran it died."""


def parse_resources(text: str | None) -> dict[str, float] | None:
    """``"GPU=1"`` / ``"GPU=1,MEMORY=8e9"`` -> ``{"GPU": 1.0, ...}`` (Dask worker resources); None or "" -> None."""
    if not text:
        return None
    out: dict[str, float] = {}
    for part in str(text).split(","):
        part = part.strip()
        if not part:
            continue
        name, sep, value = part.partition("=")
        try:
            amount = float(value)
        except ValueError:
            amount = -1.0
        if not sep or not name.strip() or not amount > 0:
            raise ExecutorError(f"--resources: {part!r} is not NAME=AMOUNT with AMOUNT > 0 (e.g. GPU=1)")
        out[name.strip()] = amount
    return out or None


# ------------------------------------------------------------------------------------------------------ pools
class TaskPool:
    """Submit ``fn(*args)`` to workers; each call returns a ``concurrent.futures.Future`` (so a job can ``wait`` on
    futures of either kind of pool the same way). ``slots``: how many tasks run at once (for bounding work in
    flight). ``close(cancel=True)`` drops queued work and stops running work where it can."""

    distributed = False
    slots = 1

    def submit(self, fn: Callable[..., Any], *args: Any, label: str = "") -> cf.Future:
        raise NotImplementedError

    def close(self, cancel: bool = False) -> None:
        raise NotImplementedError

    def __enter__(self) -> "TaskPool":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(cancel=exc_type is not None)


class LocalPool(TaskPool):
    """A spawned ``ProcessPoolExecutor`` on this machine: exactly the pools the jobs used before the seam.

    ``initializer`` must call :func:`niva.procs.watch_parent` first (every project initializer does); without
    one, the pool's workers get :func:`watch_parent` of this process.
    """

    def __init__(self, max_workers: int, initializer: Callable[..., None] | None = None, initargs: tuple = ()):
        self.slots = max(1, int(max_workers))
        if initializer is None:
            initializer, initargs = watch_parent, (os.getpid(),)
        self._executor = cf.ProcessPoolExecutor(max_workers=self.slots, mp_context=multiprocessing.get_context("spawn"),
                                                initializer=initializer, initargs=tuple(initargs))

    def submit(self, fn: Callable[..., Any], *args: Any, label: str = "") -> cf.Future:
        return self._executor.submit(fn, *args)

    def close(self, cancel: bool = False) -> None:
        """``cancel``: drop queued work and terminate the workers now (finished work is already saved);
        otherwise wait for them to finish."""
        if cancel:
            processes = list((getattr(self._executor, "_processes", None) or {}).values())
            self._executor.shutdown(wait=False, cancel_futures=True)
            for proc in processes:
                if proc.is_alive():
                    proc.terminate()
            for proc in processes:
                proc.join(timeout=10)
        else:
            self._executor.shutdown(wait=True)


# Per Dask worker process: which initializers already ran (a worker runs tasks of many pools over its life).
_INITIALIZED: set[str] = set()
_INIT_LOCK = threading.Lock()


M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # glibc mallopt() parameters (<malloc.h>)


def _undo_malloc_trim_threshold() -> bool:
    """Give the process back glibc's large-allocation behaviour when Dask's nanny set ``MALLOC_TRIM_THRESHOLD_``.

    Why: the nanny starts every worker with ``MALLOC_TRIM_THRESHOLD_=65536`` (to return memory to the OS sooner);
    that also switches off glibc's dynamic mmap threshold, so every tensor over 128 KiB is a fresh mmap + page
    faults. Measured here: the fast engine ran 2.3x slower in a worker (3.1 s against 1.35 s for the same 4
    WOMD-sized scenarios). Raising both thresholds at run time (``mallopt``) restores the speed; the cost is that a
    worker returns freed memory to the OS later. Linux / glibc only; returns whether it applied."""
    if "MALLOC_TRIM_THRESHOLD_" not in os.environ or not sys.platform.startswith("linux"):
        return False
    try:
        import ctypes

        libc = ctypes.CDLL(None)
        return bool(libc.mallopt(M_MMAP_THRESHOLD, 32 << 20)) and bool(libc.mallopt(M_TRIM_THRESHOLD, 64 << 20))
    except (OSError, AttributeError):  # not glibc
        return False


def dask_worker_setup() -> None:
    """First thing in every task on a Dask worker (once per process): end with the process that started this
    worker (the nanny, or the client of a ``local:N`` cluster; :func:`niva.procs.watch_parent`), one thread per
    numeric library unless the worker's environment says otherwise (one worker process per core is the model), and
    glibc's allocation thresholds back from the nanny's setting (:func:`_undo_malloc_trim_threshold`)."""
    watch_parent(None)
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, os.environ.get("NIVA_WORKER_THREADS", "1"))
    _undo_malloc_trim_threshold()


def _call_in_worker(init_key: str, initializer: Callable[..., None] | None, initargs: tuple,
                    fn: Callable[..., Any], *args: Any) -> Any:
    """What a Dask worker runs for every task: the pool's initializer once per process, then the task."""
    if init_key not in _INITIALIZED:
        with _INIT_LOCK:
            if init_key not in _INITIALIZED:
                dask_worker_setup()
                if initializer is not None:
                    initializer(*initargs)
                _INITIALIZED.add(init_key)
    return fn(*args)


def _noop(x: Any = None) -> Any:
    """A task that does nothing: what the scheduler-overhead benchmark submits."""
    return x


class DaskPool(TaskPool):
    """Tasks of one kind on a Dask cluster, bridged to ``concurrent.futures`` futures.

    Keys are unique per submission (``pure=False``): a rerun never picks up a stale result. ``resources`` are Dask
    worker resources (e.g. ``{"GPU": 1}``): such tasks run only on workers started with ``--resources GPU=1``.
    """

    distributed = True

    def __init__(self, client, *, name: str, initializer: Callable[..., None] | None = None, initargs: tuple = (),
                 resources: Mapping[str, float] | None = None, retries: int = DEFAULT_RETRIES, slots: int = 1,
                 address: str = "?"):
        self._client = client
        self._address = address
        self._name = name
        self._initializer = initializer
        self._initargs = tuple(initargs)
        self._init_key = f"{getattr(initializer, '__module__', '')}.{getattr(initializer, '__qualname__', '')}" \
                         f"{self._initargs!r}"
        self.resources = dict(resources) if resources else None
        self.retries = int(retries)
        self.slots = max(1, int(slots))
        self._token = uuid.uuid4().hex[:8]
        self._counter = itertools.count()
        self._live: dict[int, Any] = {}  # id(concurrent future) -> its Dask future (a dropped Dask future is cancelled)
        self._lock = threading.Lock()

    def submit(self, fn: Callable[..., Any], *args: Any, label: str = "") -> cf.Future:
        number = next(self._counter)
        key = f"niva-{self._name}-{number}-{self._token}"
        future: cf.Future = cf.Future()
        future.set_running_or_notify_cancel()
        dask_future = self._client.submit(_call_in_worker, self._init_key, self._initializer, self._initargs, fn,
                                          *args, key=key, pure=False, retries=self.retries,
                                          resources=self.resources)
        with self._lock:
            self._live[id(future)] = dask_future
        dask_future.add_done_callback(lambda df, f=future, what=label or key: self._settle(f, df, what))
        return future

    def _settle(self, future: cf.Future, dask_future, label: str) -> None:
        """Runs in a client thread when the Dask future is done: hand its outcome to the concurrent future."""
        from distributed import KilledWorker
        from distributed.client import FutureCancelledError

        outcome: BaseException | None = None
        try:
            if future.done():
                return
            try:
                future.set_result(dask_future.result())
                return
            except KilledWorker as exc:
                last = getattr(getattr(exc, "last_worker", None), "address", "?")
                outcome = TaskFailed(
                    f"{label}: every worker that ran it died ({getattr(exc, 'allowed_failures', ALLOWED_FAILURES) + 1}"
                    f" times, the last {last}); it was rerun on another worker each time")
            except (FutureCancelledError, cf.CancelledError) as exc:
                text = " ".join(str(exc).split())
                if "connection" in text.lower() or getattr(self._client, "status", "") not in ("running",
                                                                                              "newly-created"):
                    outcome = ExecutorLost(
                        f"lost the Dask scheduler {self._address} while {label} ran ({text[:160]}); finished work is "
                        "saved in the job folder - restart the scheduler and workers and rerun the same command to "
                        "resume")
                else:
                    outcome = TaskFailed(f"{label}: cancelled ({text[:200]})")
            except BaseException as exc:  # noqa: BLE001 - the task's own error, after its retries
                outcome = exc
        except BaseException as exc:  # noqa: BLE001 - never leave the job waiting on a future nobody settles
            outcome = exc
        finally:
            with self._lock:
                self._live.pop(id(future), None)
            if outcome is not None and not future.done():
                future.set_exception(outcome)

    def close(self, cancel: bool = False) -> None:
        with self._lock:
            live = list(self._live.values())
            self._live.clear()
        if cancel and live:
            try:
                self._client.cancel(live)
            except Exception:  # noqa: BLE001 - a lost scheduler cannot cancel anything: nothing is left to stop
                pass


# ------------------------------------------------------------------------------------------------- executors
class Executor:
    """Where a job's tasks run. ``pool(...)`` gives a :class:`TaskPool`; use as a context manager (``close``)."""

    kind = "local"
    distributed = False

    def pool(self, max_workers: int, *, initializer: Callable[..., None] | None = None, initargs: tuple = (),
             role: str = "score", name: str = "task") -> TaskPool:
        raise NotImplementedError

    def describe(self) -> str:
        return self.kind

    def close(self) -> None:
        pass

    def __enter__(self) -> "Executor":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()


class LocalExecutor(Executor):
    """Spawned process pools on this machine (``max_workers`` processes per pool): the default, as before."""

    def pool(self, max_workers: int, *, initializer: Callable[..., None] | None = None, initargs: tuple = (),
             role: str = "score", name: str = "task") -> LocalPool:
        return LocalPool(max_workers, initializer, initargs)


class DaskExecutor(Executor):
    """A Dask ``distributed`` cluster: ``scheduler`` is ``tcp://host:port`` (a running scheduler) or ``local:N``.

    ``resources``: Dask worker resources per task role (``{"rollout": {"GPU": 1}, "score": {"CPU": 1}}``), from
    ``--resources`` (rollout tasks) and ``--scoring-resources``. Connects lazily, on the first pool.
    """

    kind = "dask"
    distributed = True

    def __init__(self, scheduler: str, *, resources: Mapping[str, Mapping[str, float] | None] | None = None,
                 retries: int = DEFAULT_RETRIES, connect_timeout: float = CONNECT_TIMEOUT_S):
        scheduler = str(scheduler or "").strip()
        match = _LOCAL.match(scheduler)
        if match:
            self.n_local = int(match.group(1))
            if self.n_local < 1:
                raise ExecutorError(f"--scheduler {scheduler}: local:N needs N >= 1 workers")
        elif re.match(r"^(tcp|tls|inproc|ucx|ws|wss)://\S+$", scheduler):
            self.n_local = None
        else:
            raise ExecutorError(f"--scheduler {scheduler!r}: expected tcp://HOST:PORT (a running `dask scheduler`) "
                                "or local:N (a LocalCluster of N worker processes on 127.0.0.1)")
        self.scheduler = scheduler
        self.resources = {role: dict(r) for role, r in (resources or {}).items() if r}
        unknown = sorted(set(self.resources) - set(ROLES))
        if unknown:
            raise ExecutorError(f"resources for unknown task role(s) {unknown}; roles: {ROLES}")
        self.retries = int(retries)
        self.connect_timeout = float(connect_timeout)
        self._client = None
        self._cluster = None

    # -- connection
    @property
    def client(self):
        if self._client is None:
            self._connect()
        return self._client

    def _connect(self) -> None:
        try:
            import dask
            from distributed import Client, LocalCluster
        except ModuleNotFoundError as exc:  # pragma: no cover - the pinned stack has it
            raise ExecutorError(f"--executor dask needs dask[distributed] ({exc}); run `make setup`") from None
        if self.n_local is not None:
            with dask.config.set({"distributed.scheduler.allowed-failures": ALLOWED_FAILURES}):
                # Every server on the loopback interface only, no dashboards: nothing listens beyond this machine.
                # Each worker declares the resources the job's tasks ask for: on one machine every worker shares it.
                wanted: dict[str, float] = {}
                for res in self.resources.values():
                    for k, v in res.items():
                        wanted[k] = max(wanted.get(k, 0.0), v)
                self._cluster = LocalCluster(n_workers=self.n_local, threads_per_worker=1, processes=True,
                                             host="127.0.0.1", dashboard_address="127.0.0.1:0", scheduler_port=0,
                                             silence_logs=logging.ERROR, resources=wanted or None)
                self._client = Client(self._cluster, timeout=self.connect_timeout)
            return
        try:
            self._client = Client(self.scheduler, timeout=self.connect_timeout)
        except (OSError, TimeoutError) as exc:
            raise ExecutorError(f"cannot reach the Dask scheduler at {self.scheduler} within "
                                f"{self.connect_timeout:.0f} s ({' '.join(str(exc).split())[:200]}); start it "
                                "(`dask scheduler`) or check --scheduler") from None

    def workers(self) -> dict[str, dict[str, Any]]:
        """address -> the scheduler's info of each worker (``nthreads``, ``resources``, ...)."""
        return dict(self.client.scheduler_info(n_workers=-1).get("workers", {}))

    def slots(self, resources: Mapping[str, float] | None = None) -> int:
        """Threads of the workers that can run a task needing ``resources`` (at least 1: workers may join later)."""
        total = 0
        for info in self.workers().values():
            have = info.get("resources") or {}
            if resources and any(have.get(k, 0) < v for k, v in resources.items()):
                continue
            total += int(info.get("nthreads", 1))
        return max(1, total)

    def pool(self, max_workers: int, *, initializer: Callable[..., None] | None = None, initargs: tuple = (),
             role: str = "score", name: str = "task") -> DaskPool:
        """``max_workers`` is ignored: the cluster decides how many workers there are."""
        resources = self.resources.get(role)
        client = self.client
        slots = self.slots(resources)
        if resources and not any(all((info.get("resources") or {}).get(k, 0) >= v for k, v in resources.items())
                                 for info in self.workers().values()):
            log.warning("no worker of %s offers %s yet: %s tasks wait until one joins (start it with "
                        "`dask worker ... --resources %s`)", self.scheduler, resources, role,
                        ",".join(f"{k}={v:g}" for k, v in resources.items()))
        return DaskPool(client, name=name, initializer=initializer, initargs=initargs, resources=resources,
                        retries=self.retries, slots=slots, address=self.scheduler)

    def describe(self) -> str:
        extra = "".join(f" {role} resources {','.join(f'{k}={v:g}' for k, v in r.items())}"
                        for role, r in self.resources.items())
        return f"dask {self.scheduler}{extra}"

    def close(self) -> None:
        client, cluster = self._client, self._cluster
        self._client = self._cluster = None
        if client is not None:
            try:
                client.close(timeout=10)
            except Exception:  # noqa: BLE001 - a lost scheduler: nothing to close cleanly
                pass
        if cluster is not None:
            try:
                cluster.close(timeout=30)
            except Exception:  # noqa: BLE001
                pass


def make_executor(executor: str | None = "local", scheduler: str | None = None, resources: str | None = None,
                  scoring_resources: str | None = None) -> Executor:
    """The executor the command-line options name (``--executor``, ``--scheduler``, ``--resources``,
    ``--scoring-resources``). ``local`` ignores the Dask options only when none is given."""
    kind = (executor or "local").strip()
    if kind not in EXECUTORS:
        raise ExecutorError(f"--executor {kind!r}: choose one of {EXECUTORS}")
    if kind == "local":
        given = [opt for opt, value in (("--scheduler", scheduler), ("--resources", resources),
                                         ("--scoring-resources", scoring_resources)) if value]
        if given:
            raise ExecutorError(f"{', '.join(given)} {'needs' if len(given) == 1 else 'need'} --executor dask (the "
                                "local executor uses this machine's process pools)")
        return LocalExecutor()
    if not scheduler:
        raise ExecutorError("--executor dask needs --scheduler tcp://HOST:PORT (a running `dask scheduler`) or "
                            "local:N (a LocalCluster of N workers on this machine)")
    return DaskExecutor(scheduler, resources={"rollout": parse_resources(resources),
                                              "score": parse_resources(scoring_resources)})
