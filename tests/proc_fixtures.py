"""Processes of a test, read from ``/proc`` (Linux only): the children of a pid, and ``kill -9`` of a parent with the
check that its children went with it. ``BlockingPolicy`` lives here (not in a test file) so that the spawned
rollout workers of a test's child process can unpickle it: ``tests/`` is on the child's ``sys.path``.
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np

from niva.sim.baselines import ConstantVelocityPolicy


def process_state(pid: int) -> tuple[str, int] | None:
    """(state, ppid) of a live process, None when it does not exist."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return None
    fields = text[text.rindex(")") + 2:].split()
    return fields[0], int(fields[1])


def running(pid: int) -> bool:
    st = process_state(pid)
    return st is not None and st[0] not in ("Z", "X")


def children(pid: int) -> set[int]:
    out = set()
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            st = process_state(int(entry.name))
            if st is not None and st[1] == pid:
                out.add(int(entry.name))
    return out


def kill_and_check(proc: subprocess.Popen, expected: set[int]) -> None:
    """SIGKILL the parent; every process in ``expected`` (its children) must be gone within 5 s."""
    started = children(proc.pid)
    assert expected <= started, (expected, started)
    try:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        deadline = time.time() + 5.0
        while time.time() < deadline and any(running(p) for p in started):
            time.sleep(0.05)
        left = {p: process_state(p) for p in started if running(p)}
        assert not left, f"still running {time.time() - deadline + 5.0:.1f} s after kill -9 of the parent: {left}"
    finally:
        for pid in started:  # never leave orphans behind, whatever the outcome
            if running(pid):
                os.kill(pid, signal.SIGKILL)


class BlockingPolicy(ConstantVelocityPolicy):
    """Writes its worker's pid into ``pid_dir`` and then blocks: a job that is busy when it is killed."""

    name = "blocking"

    def __init__(self, pid_dir: str):
        super().__init__()
        self.pid_dir = pid_dir

    def start(self, batch, num_rollouts: int, seeds: np.ndarray):
        Path(self.pid_dir, str(os.getpid())).write_text("")
        time.sleep(600)
        return super().start(batch, num_rollouts, seeds)
