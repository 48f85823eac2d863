"""Real Dask processes for the executor tests: a scheduler and workers started as subprocesses on 127.0.0.1 only.

Every process started here is stopped by its PID (and the PIDs of its children, e.g. a nanny's worker) when the
test's :class:`Processes` is closed - also when the test fails. ``SlowConstantVelocity`` is constant velocity that
sleeps a little per step, so that a test can kill a worker (or the scheduler) while a task runs; its rollouts are
exactly constant velocity's.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil

from niva.sim.baselines import ConstantVelocityPolicy

REPO = Path(__file__).resolve().parents[1]
TESTS = Path(__file__).resolve().parent
DASK = str(Path(sys.executable).with_name("dask"))
ALLOWED_FAILURES = "2"


class SlowConstantVelocity(ConstantVelocityPolicy):
    """Constant velocity (same rollouts, byte for byte) that sleeps ``delay`` seconds per simulated step."""

    def __init__(self, noise_std: float = 0.0, delay: float = 0.03):
        super().__init__(noise_std=noise_std)
        self.delay = delay

    def step(self, state, t, obs):
        time.sleep(self.delay)
        return super().step(state, t, obs)


class DeadlyConstantVelocity(ConstantVelocityPolicy):
    """Constant velocity that SIGKILLs its own worker process whenever it is asked to simulate ``deadly`` (a
    scenario id): a task no worker survives."""

    def __init__(self, deadly: str):
        super().__init__()
        self.deadly = deadly

    def start(self, batch, num_rollouts, seeds):
        if self.deadly in batch.scenario_ids:
            os.kill(os.getpid(), signal.SIGKILL)
        return super().start(batch, num_rollouts, seeds)


class Processes:
    """Subprocesses started by one test, stopped by PID (children first collected, then each by its own PID)."""

    def __init__(self, workdir: Path):
        self.workdir = Path(workdir)
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.procs: list[subprocess.Popen] = []
        self._count = 0

    def env(self) -> dict[str, str]:
        env = dict(os.environ)
        # the tests' policy module must be importable in the workers; allowed-failures bounds the kill retries
        env["PYTHONPATH"] = os.pathsep.join([str(TESTS), str(REPO), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
        env["DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES"] = ALLOWED_FAILURES
        env.setdefault("OMP_NUM_THREADS", "1")
        return env

    def start(self, args: list[str], name: str) -> subprocess.Popen:
        self._count += 1
        log = open(self.workdir / f"{self._count:02d}-{name}.log", "wb")
        proc = subprocess.Popen(args, cwd=self.workdir, env=self.env(), stdout=log, stderr=subprocess.STDOUT,
                                start_new_session=True)
        log.close()
        self.procs.append(proc)
        return proc

    def start_scheduler(self, port: int = 0, timeout: float = 60.0) -> tuple[subprocess.Popen, str]:
        """``dask scheduler`` on 127.0.0.1 (HTTP routes on a random loopback port too); returns (process, address)."""
        self._count += 1
        info = self.workdir / f"scheduler-{self._count}.json"
        proc = self.start([DASK, "scheduler", "--host", "127.0.0.1", "--port", str(port), "--dashboard-address",
                           "127.0.0.1:0", "--scheduler-file", str(info)], "scheduler")
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                raise RuntimeError(f"dask scheduler exited with {proc.returncode}; see {self.workdir}")
            if info.exists():
                try:
                    return proc, json.loads(info.read_text())["address"]
                except (json.JSONDecodeError, KeyError):
                    pass
            time.sleep(0.1)
        raise TimeoutError("dask scheduler did not start")

    def start_worker(self, address: str, name: str, resources: str | None = None) -> subprocess.Popen:
        """``dask worker`` (nanny + one single-threaded worker process) on 127.0.0.1, in its own working folder."""
        wd = self.workdir / f"worker-{name}"
        wd.mkdir(exist_ok=True)
        args = [DASK, "worker", address, "--host", "127.0.0.1", "--nthreads", "1", "--nworkers", "1",
                "--dashboard-address", "127.0.0.1:0", "--name", name, "--local-directory", str(wd),
                "--death-timeout", "60"]
        if resources:
            args += ["--resources", resources]
        return self.start(args, f"worker-{name}")

    def pids(self) -> list[int]:
        """Every live process started here and its descendants."""
        out = []
        for proc in self.procs:
            try:
                parent = psutil.Process(proc.pid)
                out.append(parent.pid)
                out.extend(c.pid for c in parent.children(recursive=True))
            except psutil.NoSuchProcess:
                pass
        return out

    def stop(self, proc: subprocess.Popen, sig: int = signal.SIGTERM, timeout: float = 15.0) -> None:
        """Stop one started process and its descendants, each by its PID."""
        try:
            children = psutil.Process(proc.pid).children(recursive=True)
        except psutil.NoSuchProcess:
            children = []
        if proc.poll() is None:
            try:
                os.kill(proc.pid, sig)
            except ProcessLookupError:
                pass
            try:
                proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                os.kill(proc.pid, signal.SIGKILL)
                proc.wait(timeout=timeout)
        for child in children:
            try:
                child.wait(timeout=5)
            except psutil.TimeoutExpired:
                pass
            except psutil.NoSuchProcess:
                continue
            try:
                os.kill(child.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass

    def close(self) -> None:
        for proc in reversed(self.procs):  # workers first, the scheduler last
            self.stop(proc)
        self.procs.clear()


def wait_for_workers(address: str, n: int, timeout: float = 90.0) -> dict[str, dict]:
    """Block until ``n`` workers are registered; returns the scheduler's worker info (with each worker's pid)."""
    from distributed import Client

    with Client(address, timeout=30) as client:
        client.wait_for_workers(n, timeout=timeout)
        info = client.scheduler_info(n_workers=-1)["workers"]
        pids = client.run(os.getpid)
    for addr, worker in info.items():
        worker["pid"] = pids.get(addr)
    return info


def listening_addresses(pids: list[int]) -> set[str]:
    """The IP addresses the given processes listen on (TCP)."""
    out = set()
    for pid in pids:
        try:
            conns = psutil.Process(pid).net_connections(kind="inet")
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            continue
        out.update(c.laddr.ip for c in conns if c.status == psutil.CONN_LISTEN)
    return out
