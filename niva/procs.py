"""Worker processes that end with the job that started them.

Why: a spawned pool worker waits for its next task on a pipe whose write end it holds itself, so it never sees EOF.
When the job is killed with ``kill -9`` (or the OOM killer, or a closed terminal) nothing tells the workers: they
stay alive under PID 1, idle and holding their memory (an official-scoring worker holds ~0.9 GB of TensorFlow),
forever - and so does the multiprocessing resource tracker, which exits only once every client's pipe has closed.

:func:`watch_parent` is the one remedy, started first thing in every pool's initializer (``niva.jobs.rollout_writer``,
``niva.wosac.official``, ``niva.data.cache``, ``niva.jobs.ablation_stages``):

- on Linux, ``prctl(PR_SET_PDEATHSIG, SIGTERM)``: the kernel signals the worker the moment its parent dies, even
  while the worker is deep in a C call;
- everywhere, a daemon thread that compares ``os.getppid()`` with the parent's pid every second and calls
  ``os._exit`` when the worker has been re-parented (the backstop where prctl is missing or the signal is caught).

Once the workers are gone the resource tracker sees EOF on its pipe and exits by itself (tests/base/test_procs.py).
"""

from __future__ import annotations

import ctypes
import logging
import os
import signal
import sys
import threading
import time

log = logging.getLogger(__name__)

PR_SET_PDEATHSIG = 1  # <linux/prctl.h>
ORPHAN_EXIT_CODE = 128 + signal.SIGTERM  # what the shell shows for a process ended by the death signal
POLL_SECONDS = 1.0

_watching: int | None = None  # the parent pid this process already watches (initializers may run twice)


def _set_death_signal(sig: int) -> bool:
    """Ask the Linux kernel to send ``sig`` to this process when its parent dies; False where unavailable.

    The kernel ties this to the parent *thread* that created the process; the project's pools start their workers
    from the thread that owns the pool, which lives as long as the pool (the polling thread covers the rest).
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(PR_SET_PDEATHSIG, ctypes.c_ulong(int(sig)), ctypes.c_ulong(0), ctypes.c_ulong(0),
                      ctypes.c_ulong(0)) != 0:
            log.debug("prctl(PR_SET_PDEATHSIG) failed: errno %d", ctypes.get_errno())
            return False
    except (OSError, AttributeError) as exc:  # no libc symbol (musl variants, sandboxes): the thread remains
        log.debug("prctl unavailable: %s", exc)
        return False
    return True


def _exit_orphan(parent_pid: int) -> None:
    """End this process at once: its parent is gone, so nobody will collect its results."""
    try:
        os.write(2, f"niva worker {os.getpid()}: parent {parent_pid} is gone; exiting\n".encode())
    except OSError:  # stderr was the dead parent's pipe
        pass
    os._exit(ORPHAN_EXIT_CODE)


def _poll_parent(parent_pid: int, interval: float) -> None:
    while True:
        time.sleep(interval)
        if os.getppid() != parent_pid:
            _exit_orphan(parent_pid)


def watch_parent(parent_pid: int | None = None, *, interval: float = POLL_SECONDS,
                 death_signal: int | None = signal.SIGTERM) -> None:
    """Make this (worker) process exit when ``parent_pid`` - its direct parent - dies.

    Call it first in a pool initializer, with the parent's ``os.getpid()`` passed in ``initargs``: given
    explicitly, a parent that died while the worker was still starting is noticed too (the worker has already been
    re-parented, so it exits here). ``None`` means the current parent. ``death_signal=None`` skips the prctl and
    relies on the polling thread alone. Idempotent per parent pid.
    """
    global _watching
    if parent_pid is None:
        parent_pid = os.getppid()
    parent_pid = int(parent_pid)
    if _watching == parent_pid:
        return
    if death_signal is not None:
        _set_death_signal(death_signal)
    if os.getppid() != parent_pid:  # the parent died before (or while) the death signal was armed
        _exit_orphan(parent_pid)
    threading.Thread(target=_poll_parent, args=(parent_pid, float(interval)), name="niva-watch-parent",
                     daemon=True).start()
    _watching = parent_pid
