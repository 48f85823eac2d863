"""The layout of a rollout folder (``OUT/rollouts/``) and how its records are read and its files trusted.

- ``<scenario_id>.binproto``: one validated ``ScenarioRollouts`` per scenario (:mod:`niva.wosac.submission`).
- ``_timing.jsonl``: one line per simulated scenario (policy ``ms``, the ``bytes`` and ``crc32`` of the file
  written, ...); a distributed executor's workers write ``_timing.parts/<host>-<pid>.jsonl`` instead.
- ``_run.json``: policy, its settings, seed and rollout count.

Why here, in the submission layer: the writer (:mod:`niva.jobs.rollout_writer`) and the readers (scoring reports,
``niva package``) share this layout, and the check of a finished file parses it as a ``ScenarioRollouts``.
"""

from __future__ import annotations

import json
import logging
import os
import zlib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Iterator

from niva.wosac.submission import (
    ROLLOUT_SUFFIX,
    SUBMISSION_STEPS,
    TRAJECTORY_FIELDS,
    list_rollout_files,
    read_scenario_rollouts,
    rollout_path,
)

log = logging.getLogger(__name__)

ROLLOUTS_SUBDIR = "rollouts"
TIMING_FILE = "_timing.jsonl"
TIMING_PARTS = "_timing.parts"  # distributed workers: one timing JSONL per worker process
RUN_FILE = "_run.json"


def rollouts_dir(out_dir: str | os.PathLike) -> Path:
    return Path(out_dir) / ROLLOUTS_SUBDIR


def logged_with_rollouts(data, rollouts: str | os.PathLike, max_scenarios: int | None = None) -> Iterator[tuple]:
    """``(Scenario, ScenarioRollouts)`` protos of the scenarios of ``data`` (paths/globs) that have a file in the
    rollout folder ``rollouts``, in the data's order, at most ``max_scenarios``: what every diagnosis of a rollout
    folder against its log reads."""
    from niva.data.womd import expand_paths, read_scenarios

    found = 0
    for scenario in read_scenarios(expand_paths(data)):
        if max_scenarios is not None and found >= max_scenarios:
            return
        path = rollout_path(rollouts, scenario.scenario_id)
        if path.is_file():
            found += 1
            yield scenario, read_scenario_rollouts(path)


def read_timing(out_or_rollouts_dir: str | os.PathLike) -> dict[str, dict[str, Any]]:
    """scenario_id -> its last timing record (``ms``, ``batch_size``, ``num_agents``, ``policy``, ...).

    Reads ``_timing.jsonl`` and the distributed workers' ``_timing.parts/*.jsonl``; of several records of one
    scenario the latest ``written_at`` wins (records without one, from older runs, rank below and by line order)."""
    root = Path(out_or_rollouts_dir)
    rdir = root if (root / TIMING_FILE).exists() or (root / TIMING_PARTS).is_dir() else rollouts_dir(root)
    files = [rdir / TIMING_FILE]
    if (rdir / TIMING_PARTS).is_dir():
        files += sorted((rdir / TIMING_PARTS).glob("*.jsonl"))
    records: dict[str, dict[str, Any]] = {}
    rank: dict[str, tuple] = {}
    for file_number, path in enumerate(files):
        if not path.exists():
            continue
        for line_number, line in enumerate(path.read_text().splitlines()):
            line = line.strip()
            if not line:
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line cut by a crash
            if not isinstance(rec, dict) or "scenario_id" not in rec:
                continue
            order = (float(rec.get("written_at") or 0.0), file_number, line_number)
            sid = rec["scenario_id"]
            if sid not in rank or order >= rank[sid]:
                rank[sid] = order
                records[sid] = rec
    return records


def file_digest(path: str | os.PathLike) -> tuple[int, str]:
    """(length in bytes, crc32 as 8 hex digits) of a file: recorded when a rollout file is written, compared when
    a resumed run would skip it (crc32: cheap, and a cut or overwritten file cannot keep both)."""
    crc, size = 0, 0
    with open(path, "rb") as f:
        while chunk := f.read(1 << 20):
            crc = zlib.crc32(chunk, crc)
            size += len(chunk)
    return size, f"{crc:08x}"


def rollout_damage(path: Path, record: dict[str, Any] | None, num_rollouts: int) -> str | None:
    """Why the finished rollout file ``path`` cannot be trusted (e.g. "5000 bytes, expected 81234"), or None.

    With ``bytes``/``crc32`` in its timing ``record`` the file must match both; a file without them (written by an
    older niva, or by a job killed between writing the file and its timing line) must parse as a ``ScenarioRollouts``
    of this scenario with ``num_rollouts`` joint scenes of one agent count whose very last trajectory has all its
    steps - what a cut file cannot have (the full per-object check would cost minutes on a 44k-scenario folder;
    the files were validated before they were written).
    """
    try:
        size = path.stat().st_size
        if record is not None and "bytes" in record and "crc32" in record:
            if size != record["bytes"]:
                return f"{size} bytes, expected {record['bytes']}"
            size, crc = file_digest(path)
            return None if crc == record["crc32"] else f"{size} bytes, crc32 {crc}, expected {record['crc32']}"
        proto = read_scenario_rollouts(path)
    except OSError as exc:
        return f"unreadable: {exc.strerror or exc}"
    except Exception:  # noqa: BLE001 - SubmissionError or anything else the parser raises: the file is unusable
        return f"{size} bytes, not a complete ScenarioRollouts"
    scenario_id = path.name[: -len(ROLLOUT_SUFFIX)]
    if proto.scenario_id != scenario_id:
        return f"{size} bytes, holds scenario {proto.scenario_id!r}"
    scenes = proto.joint_scenes
    if len(scenes) != num_rollouts:
        return f"{size} bytes, {len(scenes)} joint scenes, expected {num_rollouts}"
    agents = {len(scene.simulated_trajectories) for scene in scenes}
    if len(agents) != 1 or 0 in agents:
        return f"{size} bytes, joint scenes of {sorted(agents)} agents"
    last = scenes[-1].simulated_trajectories[-1]
    steps = min(len(getattr(last, name)) for name in TRAJECTORY_FIELDS)
    return None if steps == SUBMISSION_STEPS else f"{size} bytes, last trajectory has {steps} steps"


def verify_finished_rollouts(rdir: str | os.PathLike, num_rollouts: int) -> list[str]:
    """Check every rollout file a resumed run would skip; delete the damaged ones so this run redoes them.

    Why before the run and not at the skip: the check runs once, in the parent, before any worker starts, so the
    workers' "the file exists" test stays a plain stat. Returns one message per damaged file, each also logged as a
    warning: ``OUT/rollouts/X.binproto is damaged (5000 bytes, expected 81234): redoing it``. An intact folder is
    left untouched (only read).
    """
    rdir = Path(rdir)
    files = list_rollout_files(rdir) if rdir.is_dir() else []
    if not files:
        return []
    records = read_timing(rdir)

    def check(path: Path) -> str | None:
        return rollout_damage(path, records.get(path.name[: -len(ROLLOUT_SUFFIX)]), num_rollouts)

    with ThreadPoolExecutor(max_workers=min(8, os.cpu_count() or 1)) as pool:  # crc32 and reads release the GIL
        reasons = list(pool.map(check, files))
    messages = []
    for path, reason in zip(files, reasons):
        if reason is None:
            continue
        message = f"{path} is damaged ({reason}): redoing it"
        log.warning(message)
        path.unlink(missing_ok=True)
        messages.append(message)
    return messages
