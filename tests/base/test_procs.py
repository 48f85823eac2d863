"""Workers die with their job: ``kill -9`` of the parent leaves no worker, manager or resource tracker behind.

Each test starts a real parent process, waits until its workers are up, kills the parent with SIGKILL and checks
that every process the parent had started is gone within a few seconds (a zombie left for PID 1 to reap counts as
gone: it holds no memory and runs nothing).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from proc_fixtures import children, kill_and_check

REPO = Path(__file__).resolve().parents[2]
TESTS = Path(__file__).resolve().parents[1]  # the shared fixture modules, for the child process below

linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc to find the processes")


def _wait_for(predicate, timeout: float, what: str, proc: subprocess.Popen | None = None) -> None:
    deadline = time.time() + timeout
    while time.time() < deadline:
        if predicate():
            return
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"the parent exited ({proc.returncode}) before {what}: {proc.stderr.read()}")
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


PARENT_POOL = textwrap.dedent("""
    import json, multiprocessing, os, sys, time
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import resource_tracker
    from niva.procs import watch_parent

    ctx = multiprocessing.get_context("spawn")
    pool = ProcessPoolExecutor(2, mp_context=ctx, initializer=watch_parent, initargs=(os.getpid(),))
    pool.submit(time.sleep, 600)          # one busy worker ...
    pool.submit(os.getpid).result()       # ... and one idle one (both have run the initializer)
    info = {"workers": sorted(pool._processes), "tracker": resource_tracker._resource_tracker._pid}
    with open(sys.argv[1] + ".tmp", "w") as f:
        json.dump(info, f)
    os.replace(sys.argv[1] + ".tmp", sys.argv[1])
    time.sleep(600)
""")


@linux_only
def test_spawned_pool_workers_and_resource_tracker_exit_when_the_parent_is_killed(tmp_path):
    info_path = tmp_path / "info.json"
    proc = subprocess.Popen([sys.executable, "-c", PARENT_POOL, str(info_path)], cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for(info_path.exists, 60, "the pool's workers", proc)
        info = json.loads(info_path.read_text())
        assert len(info["workers"]) == 2 and info["tracker"]
        kill_and_check(proc, {*info["workers"], info["tracker"]})
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


PARENT_RUNNER = textwrap.dedent("""
    import sys
    sys.path.insert(0, sys.argv[1])
    from harness_fixtures import write_shards
    from niva.jobs.rollout_writer import run_rollouts
    from proc_fixtures import BlockingPolicy

    root = sys.argv[2]
    import pathlib
    write_shards(pathlib.Path(root) / "data", num_shards=2, per_shard=1)
    run_rollouts(BlockingPolicy(root + "/pids"), root + "/data/*.tfrecord-*", root + "/out", workers=2,
                 num_rollouts=1, progress=False)
""")


@linux_only
def test_killed_rollout_job_leaves_no_worker_manager_or_tracker(tmp_path):
    """The runner's pool workers (busy in a policy), its queue manager and the resource tracker all go."""
    pid_dir = tmp_path / "pids"
    pid_dir.mkdir()
    proc = subprocess.Popen([sys.executable, "-c", PARENT_RUNNER, str(TESTS), str(tmp_path)], cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for(lambda: len(list(pid_dir.iterdir())) == 2, 120, "both rollout workers", proc)
        workers = {int(p.name) for p in pid_dir.iterdir()}
        assert len(children(proc.pid) - workers) >= 2  # the queue's manager process and the resource tracker
        kill_and_check(proc, workers)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_every_project_pool_initializer_watches_its_parent(monkeypatch):
    """The official scorer's initializer arms the watch before it imports TensorFlow (so no TF here)."""
    from niva.jobs import rollout_writer
    from niva.wosac import official

    class Armed(Exception):
        pass

    def fake_watch(parent_pid, **_):
        raise Armed(parent_pid)

    pool = official.OfficialScorerPool("2024", workers=1)
    try:
        assert pool._executor._initializer is official._worker_init
        assert pool._executor._initargs[-1] == os.getpid()
    finally:
        pool.close()
    monkeypatch.setattr(official, "watch_parent", fake_watch)
    with pytest.raises(Armed, match="4242"):
        official._worker_init("2024", 1, 4242)
    monkeypatch.setattr(rollout_writer, "watch_parent", fake_watch)
    with pytest.raises(Armed, match="4242"):
        rollout_writer._worker_init(1, 4242)


class _Made(Exception):
    """Raised by a fake pool constructor, carrying the initializer it was given."""


def _fake_pool(*args, initializer=None, initargs=(), **kwargs):
    raise _Made(initializer, tuple(initargs))


def test_preprocess_and_ablation_pools_watch_their_parent(monkeypatch, tmp_path):
    """The other two pools (preprocess workers, the ablation's training child) get the same initializer."""
    import concurrent.futures
    import multiprocessing

    from niva.data.cache import preprocess
    from niva.jobs.ablation_stages import train_in_fresh_process
    from niva.procs import watch_parent

    monkeypatch.setattr(multiprocessing.get_context("spawn"), "Pool", _fake_pool)
    sources = []
    for k in range(2):
        sources.append(tmp_path / f"s{k}.tfrecord")
        sources[-1].write_bytes(b"")
    with pytest.raises(_Made) as made:
        preprocess(sources, tmp_path / "cache", workers=2, progress=False)
    assert made.value.args == (watch_parent, (os.getpid(),))
    monkeypatch.setattr(concurrent.futures, "ProcessPoolExecutor", _fake_pool)
    with pytest.raises(_Made) as made:
        train_in_fresh_process(None, None, None, tmp_path)
    assert made.value.args == (watch_parent, (os.getpid(),))


def test_watch_parent_exits_a_process_whose_parent_is_already_gone():
    """A worker still starting when its parent died has been re-parented: it exits at once, with the orphan code."""
    from niva.procs import ORPHAN_EXIT_CODE

    code = "import os; from niva.procs import watch_parent; watch_parent(os.getppid() + 999999); print('alive')"
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60,
                          check=False)
    assert done.returncode == ORPHAN_EXIT_CODE and "alive" not in done.stdout
    assert "is gone; exiting" in done.stderr
