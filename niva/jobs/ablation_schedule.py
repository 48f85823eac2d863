"""Running an ablation job's trainings and evaluations side by side: ``schedule.slots`` at a time, each in a process.

Why: on the 2-core box one training or one evaluation keeps one core busy (one PyTorch thread each: more threads
only oversubscribe the cores), so a job that trains and evaluates one cell after the other leaves half the machine
idle for hours. With two slots a long training runs beside the evaluations of the cells whose models are ready
(the shipped default's), and two trainings run together. Per-cell figures stay per cell: every task runs in a
process of its own (:func:`call_in_fresh_process`), so a cell's process CPU time and peak RSS are its own.

:func:`run_tasks` is the whole scheduler: tasks with at most one prerequisite (an evaluation needs its model),
the ready ones started largest ``priority`` first (longest training first, so the slots end together), results
handed to ``on_done`` in the calling thread as they finish (where the cell records are written, atomically, as in
the one-at-a-time runner: a killed job resumes from them).
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Task:
    """``run(result of needs)`` (None without a prerequisite); ``key`` names it for ``needs`` and ``on_done``."""

    key: str
    run: Callable[[Any], Any]
    needs: str | None = None
    priority: float = 0.0


def run_tasks(tasks: Sequence[Task], slots: int, on_done: Callable[[Task, Any], None]) -> dict[str, Any]:
    """Run every task on ``slots`` threads; a task starts once its prerequisite has finished. Returns the results
    by key. The first exception stops new starts, lets the running tasks finish, and is raised."""
    keys = [t.key for t in tasks]
    if len(set(keys)) != len(keys):
        raise ValueError("task keys must be unique")
    known = set(keys)
    missing = sorted({t.needs for t in tasks if t.needs is not None and t.needs not in known})
    if missing:
        raise ValueError(f"tasks need tasks that are not scheduled: {missing}")
    pending = list(tasks)
    results: dict[str, Any] = {}
    running: dict[cf.Future, Task] = {}
    with cf.ThreadPoolExecutor(max_workers=max(1, slots), thread_name_prefix="ablation-slot") as pool:
        try:
            while pending or running:
                ready = [t for t in pending if t.needs is None or t.needs in results]
                ready.sort(key=lambda t: -t.priority)  # stable: plan order among equals
                for task in ready[: max(1, slots) - len(running)]:
                    pending.remove(task)
                    running[pool.submit(task.run, results.get(task.needs) if task.needs else None)] = task
                if not running:
                    raise ValueError(f"tasks wait on each other: {[t.key for t in pending]}")
                done, _ = cf.wait(running, return_when=cf.FIRST_COMPLETED)
                for future in done:
                    task = running.pop(future)
                    results[task.key] = future.result()
                    on_done(task, results[task.key])
        except BaseException:
            pending.clear()
            raise
    return results


def call_in_fresh_process(fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
    """``fn(*args, **kwargs)`` in a spawned child that ends with this process (``niva.procs.watch_parent``): its CPU
    time and memory are its own, and a crash in it is an exception here. ``fn`` and the arguments must pickle."""
    from niva.procs import watch_parent

    ctx = multiprocessing.get_context("spawn")
    with cf.ProcessPoolExecutor(max_workers=1, mp_context=ctx, initializer=watch_parent,
                                initargs=(os.getpid(),)) as pool:
        return pool.submit(fn, *args, **kwargs).result()
