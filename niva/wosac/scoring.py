"""Score a data set's rollouts with the official engine, the fast engine or both - resumably.

Why this shape: scoring a WOMD split takes hours with the official engine, so every finished scenario is appended
(and fsync'ed) to a JSONL store the moment it arrives; a crash, a killed worker or Ctrl-C loses nothing and the
same command resumes, skipping every scenario whose rollout file is unchanged and whose stored record is intact
(each line carries the crc32 of its record; see :class:`ScoreStore`). Scenarios stream from the TFRecord shards
with a bounded number in flight, so memory does not grow with the split.

Engines: ``official`` (the reference), ``fast`` (``niva.wosac.fast``, imported only when asked for), ``both``
(fast on every scenario, official on all of them or on a seeded sample, and the largest per-field differences
as parity evidence). The fast engine's contract is ``niva.wosac.fast.score_scenarios(scenarios, rollouts,
config) -> list[dict]`` returning the per-scenario dicts of docs/ARCHITECTURE.md.

Executors (:mod:`niva.executor`): locally, the official engine runs in this machine's spawned pool (one scenario
per task) and the fast engine in this process, as always. On a Dask cluster both engines run as tasks of a group of
scenarios: up to ``FAST_BATCH`` for the fast engine (its figures do not depend on the batching, bit for bit) and
``DASK_OFFICIAL_GROUP`` for the official one, smaller when a job is too small to keep every worker busy. A task
carries only file paths, record offsets and fingerprints (no scenario bytes through the scheduler); each worker
reads its scenarios from the shared data and returns the records, and this process alone appends them to the store
(one writer, so the store's append + fsync stays atomic whatever storage it is on). A group whose task failed for
good is reported per scenario in ``errors``; losing the scheduler raises :class:`ScoringInterrupted` (a rerun
resumes from the store).
"""

from __future__ import annotations

import hashlib
import importlib
import json
import logging
import math
import os
import random
import re
import threading
import time
import warnings
import zlib
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, wait
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from niva.executor import Executor, ExecutorLost, TaskFailed
from niva.wosac.config import NAMED_CONFIGS, load_metrics_config, resolve_config_path

log = logging.getLogger(__name__)

ENGINES = ("official", "fast", "both")
FAST_BATCH = 64
DASK_OFFICIAL_GROUP = 4  # official scenarios per Dask task (10-60 s each: small groups balance the cluster)
RECORD_CRC = "_crc32"  # the store line's checksum of its record; never part of the record itself
_SCENARIO_ID = re.compile(r'"scenario_id"\s*:\s*("(?:[^"\\]|\\.)*")')


class ScoringInterrupted(RuntimeError):
    """A worker died or the run was interrupted; what finished is saved and a rerun resumes."""


@dataclass
class ScoringResult:
    records: list[dict[str, Any]]  # the reported per-scenario metrics (official where it scored all, else fast)
    engine: str  # the engine that produced ``records``
    by_engine: dict[str, list[dict[str, Any]]]
    parity: dict[str, Any] | None
    errors: list[dict[str, str]]
    missing_rollouts: list[str]  # scenarios of the data with no rollout file
    unmatched_rollouts: list[str]  # rollout files whose scenario is not in the data
    n_resumed: dict[str, int]
    wall_seconds: float
    stores: dict[str, str] = field(default_factory=dict)


# ------------------------------------------------------------------------------------------------------- store
def record_crc(record: dict[str, Any]) -> str:
    """crc32 of a record's canonical JSON: stored on its line, so a resumed run can tell a damaged line from a score.

    Canonical (sorted keys) JSON of the parsed record reproduces the written text exactly (floats print as their
    shortest round-trip form), so the check needs no copy of the original bytes.
    """
    text = json.dumps(record, allow_nan=True, sort_keys=True)
    return f"{zlib.crc32(text.encode('utf-8')):08x}"


def _parse_line(raw: bytes) -> tuple[dict[str, Any] | None, str]:
    """(record, "") for an intact store line, else (None, why it is damaged)."""
    from niva.wosac.aggregate import METRIC_FIELDS

    try:
        rec = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError):
        return None, "not JSON"
    if not isinstance(rec, dict) or not isinstance(rec.get("scenario_id"), str):
        return None, "no scenario_id"
    stored = rec.pop(RECORD_CRC, None)
    if stored is not None and stored != record_crc(rec):
        return None, f"crc32 {record_crc(rec)}, expected {stored}"
    bad = [f for f in METRIC_FIELDS
           if not isinstance(rec.get(f), (int, float)) or isinstance(rec.get(f), bool)]
    if bad:
        return None, f"{len(bad)} metric field(s) missing or not numbers, e.g. {bad[0]}"
    return rec, ""


def _ends_with_newline(path: Path) -> bool:
    with open(path, "rb") as f:
        f.seek(-1, os.SEEK_END)
        return f.read(1) == b"\n"


class ScoreStore:
    """Append-only JSONL of per-scenario results for one engine and config.

    Each line is one record plus ``_crc32`` (:func:`record_crc`; lines of older stores without it are checked for
    JSON, a scenario_id and every metric field instead). A damaged line - torn by a crash mid-write, cut by a full
    disk, overwritten - is never trusted: its scenario is redone, with a warning naming the file, the line and the
    scenario, and the store is rewritten without it (atomically; an intact store is only read), so the next
    append starts on a line of its own and the warning is not repeated by every later run.
    """

    def __init__(self, path: Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.records: dict[str, dict[str, Any]] = {}
        self.damaged: list[str] = []  # the warnings given for this store's damaged lines
        if self.path.exists():
            self._load()
        self._fh = None

    def _load(self) -> None:
        from niva.atomic import atomic_write_bytes

        kept: list[bytes] = []
        broken: list[tuple[int, str, str | None]] = []  # (line number, why, the scenario it names)
        for number, raw in enumerate(self.path.read_bytes().split(b"\n"), start=1):
            if not raw.strip():
                continue
            rec, why = _parse_line(raw)
            if rec is None:
                match = _SCENARIO_ID.search(raw.decode("utf-8", errors="replace"))
                try:
                    sid = json.loads(match.group(1)) if match else None
                except json.JSONDecodeError:
                    sid = None
                broken.append((number, why, sid))
                continue
            kept.append(raw)
            self.records[rec["scenario_id"]] = rec
        if not broken:
            return
        for number, why, sid in broken:
            if sid is not None and sid in self.records:
                log.info("%s line %d is damaged (%s); scenario %s has a later intact line", self.path, number, why,
                         sid)
                continue
            what = f"redoing scenario {sid}" if sid is not None else "ignoring it (it names no scenario)"
            message = f"{self.path} line {number} is damaged ({why}): {what}"
            log.warning(message)
            self.damaged.append(message)
        atomic_write_bytes(self.path, b"".join(line + b"\n" for line in kept))

    def done(self, scenario_id: str, fingerprint: str) -> dict[str, Any] | None:
        rec = self.records.get(scenario_id)
        return rec if rec is not None and rec.get("rollout_fingerprint") == fingerprint else None

    def append(self, record: dict[str, Any]) -> None:
        if self._fh is None:
            self._fh = open(self.path, "a", encoding="utf-8")
            if self._fh.tell() and not _ends_with_newline(self.path):
                self._fh.write("\n")  # never glue a record onto a line cut short by a crash
        line = {**record, RECORD_CRC: record_crc(record)}
        self._fh.write(json.dumps(line, allow_nan=True) + "\n")
        self._fh.flush()
        os.fsync(self._fh.fileno())
        self.records[record["scenario_id"]] = record

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None


def config_tag(config: str | os.PathLike) -> str:
    """'2024' / '2025', or a content hash of a textproto path (so two configs never share a store)."""
    key = str(config)
    if key in NAMED_CONFIGS:
        return key
    return "cfg-" + hashlib.sha1(resolve_config_path(key).read_bytes()).hexdigest()[:10]


def rollout_fingerprint(path: Path) -> str:
    st = path.stat()
    return f"{st.st_size}:{st.st_mtime_ns}"


# ------------------------------------------------------------------------------------------------------ inputs
def iter_scenarios(paths: Sequence[Path], skip_corrupt: bool = False) -> Iterator[tuple[Path, Any]]:
    """(file, Scenario proto) for every scenario of the files, streamed in file order (corrupt records raise, or
    are logged and skipped with ``skip_corrupt``)."""
    from niva.data.womd import iter_file_scenarios

    for path in paths:
        for scenario in iter_file_scenarios(path, skip_corrupt=skip_corrupt):
            yield path, scenario


def _located_scenarios(paths: Sequence[Path], skip_corrupt: bool = False) -> Iterator[tuple[Path, int, int, Any]]:
    """(file, record index, record offset, Scenario proto): :func:`iter_scenarios` plus where each record is."""
    from niva.data.womd import iter_located_scenarios

    for path in paths:
        for index, offset, scenario in iter_located_scenarios(path, skip_corrupt=skip_corrupt):
            yield path, index, offset, scenario


def rollout_files(rollouts_dir: Path) -> dict[str, Path]:
    """scenario_id -> its rollout file (``<scenario_id>.binproto``, the runner's layout)."""
    from niva.wosac.submission import ROLLOUT_SUFFIX, list_rollout_files

    if not rollouts_dir.is_dir():
        raise FileNotFoundError(f"{rollouts_dir}: no such rollouts folder")
    return {p.name[: -len(ROLLOUT_SUFFIX)]: p for p in list_rollout_files(rollouts_dir)}


# ------------------------------------------------------------------------------------------------------ driver
def _progress(total: int, desc: str, enabled: bool):
    from niva.progress import progress_bar

    return progress_bar(total=total, desc=desc, unit="scen", disable=not enabled, dynamic_ncols=True)


@contextmanager
def _closing(pool, store: ScoreStore):
    """Close a scoring pool: normally when its block ends, at once (cancelling what is queued) on an error. An
    interruption or a lost cluster becomes :class:`ScoringInterrupted`, saying how much is saved for the resume."""
    try:
        yield pool
    except ExecutorLost as exc:
        pool.close(cancel=True)
        raise ScoringInterrupted(f"{exc}; {len(store.records)} scenarios are saved in {store.path}") from None
    except KeyboardInterrupt:
        pool.close(cancel=True)
        raise ScoringInterrupted(
            f"interrupted; {len(store.records)} scenarios are saved in {store.path}; rerun to resume"
        ) from None
    except BaseException:
        pool.close(cancel=True)
        raise
    pool.close()


def _run_official(
    tasks: Iterator[tuple[str, bytes, Path, str]], store: ScoreStore, config: str, workers: int,
    bar, errors: list[dict[str, str]], on_record: Callable[[dict], None] | None = None,
) -> None:
    from niva.wosac.official import OfficialScorerPool

    in_flight: dict = {}
    max_in_flight = 2 * max(1, workers)
    pool = OfficialScorerPool(config, workers)
    with _closing(pool, store):
        exhausted = False
        while in_flight or not exhausted:
            while not exhausted and len(in_flight) < max_in_flight:
                try:
                    sid, payload, path, fp = next(tasks)
                except StopIteration:
                    exhausted = True
                    break
                in_flight[pool.submit(payload, path)] = (sid, fp)
            if not in_flight:
                break
            finished, _ = wait(list(in_flight), return_when=FIRST_COMPLETED)
            for fut in finished:
                sid, fp = in_flight.pop(fut)
                try:
                    rec = fut.result()
                except BrokenProcessPool as exc:
                    raise ScoringInterrupted(
                        f"a scoring worker died ({exc}); {len(store.records)} scenarios are saved in {store.path}; "
                        "rerun the same command to resume"
                    ) from None
                except Exception as exc:  # noqa: BLE001 - one bad scenario must not stop a 44k-scenario run
                    errors.append({"scenario_id": sid, "engine": "official", "error": str(exc)})
                    bar.update(1)
                    continue
                rec["rollout_fingerprint"] = fp
                rec["engine"] = "official"
                store.append(rec)
                if on_record:
                    on_record(rec)
                bar.update(1)


def load_fast_engine():
    """``niva.wosac.fast`` with its ``score_scenarios`` entry point, or a clear error saying it is not there."""
    try:
        module = importlib.import_module("niva.wosac.fast")
    except ModuleNotFoundError as exc:
        if not (exc.name and exc.name.startswith("niva.wosac.fast")):
            raise
        module = None
    if module is None or not callable(getattr(module, "score_scenarios", None)):
        raise RuntimeError(
            "engine 'fast' needs the fast metric engine (niva.wosac.fast.score_scenarios(scenarios, rollouts, "
            "config) -> list of per-scenario dicts), which is not in this tree yet; use --engine official"
        )
    return module


def _fast_score_batch(batch: Sequence[tuple[str, bytes, Path | str, str]], config,
                      ) -> tuple[list[dict[str, Any]], list[dict[str, str]]]:
    """Score one batch ``[(scenario_id, scenario bytes, rollout file, fingerprint), ...]`` with the fast engine:
    (records in batch order, errors). The one batch step of both executors (the same batches give the same bits)."""
    from waymo_open_dataset.protos import scenario_pb2

    from niva.wosac.official import tl_guard_reason_from_map
    from niva.wosac.submission import read_scenario_rollouts

    fast = load_fast_engine()
    records: list[dict[str, Any]] = []
    errors: list[dict[str, str]] = []
    scenarios, rollouts, fps = [], [], []
    for sid, payload, path, fp in batch:
        try:
            rollouts.append(read_scenario_rollouts(path))
        except Exception as exc:  # noqa: BLE001
            errors.append({"scenario_id": sid, "engine": "fast", "error": str(exc)})
            continue
        scenarios.append(scenario_pb2.Scenario.FromString(payload))
        fps.append(fp)
    if not scenarios:
        return records, errors
    failed: dict[str, str] = {}
    start = time.perf_counter()
    recs = fast.score_scenarios(scenarios, rollouts, config,
                                on_error=lambda sid, exc: failed.__setitem__(sid, str(exc)))
    per = (time.perf_counter() - start) / len(scenarios)
    by_id = {r["scenario_id"]: r for r in recs}
    for scenario, fp in zip(scenarios, fps):
        sid = scenario.scenario_id
        if sid not in by_id:
            errors.append({"scenario_id": sid, "engine": "fast",
                           "error": f"scenario {sid}: {failed.get(sid, 'not scored by the fast engine')}"})
            continue
        rec = dict(by_id[sid])
        if "tl_guard_applied" not in rec:  # the same bookkeeping as the official engine's map-based cases
            reason = tl_guard_reason_from_map(scenario)
            rec["tl_guard_applied"], rec["tl_guard_reason"] = reason is not None, reason
        rec.setdefault("score_seconds", per)
        rec["rollout_fingerprint"] = fp
        rec["engine"] = "fast"
        records.append(rec)
    return records, errors


def _run_fast(
    tasks: Iterator[tuple[str, bytes, Path, str]], store: ScoreStore, config_name: str, bar,
    errors: list[dict[str, str]],
) -> None:
    load_fast_engine()
    config = load_metrics_config(config_name)

    def flush(batch):
        records, errs = _fast_score_batch(batch, config)
        for err in errs:
            errors.append(err)
            bar.update(1)
        for rec in records:
            store.append(rec)
            bar.update(1)

    batch = []
    for task in tasks:
        batch.append(task)
        if len(batch) >= FAST_BATCH:
            flush(batch)
            batch = []
    flush(batch)


# ------------------------------------------------------------------------------------------- distributed
# One scenario of a distributed scoring task: where its record is (a shard of the shared data, the record's index
# and byte offset there), its rollout file and that file's fingerprint. Paths are absolute (workers may run in
# another working directory).
ScoreRef = tuple[str, str, int, int, str, str]  # (scenario_id, data file, record index, offset, rollout file, fp)

_GROUP_LOCK = threading.Lock()  # one scoring group at a time per process (the TL guard's bookkeeping is global)
_GROUP_CONFIGS: dict[str, Any] = {}


def score_group(engine: str, config_key: str, refs: Sequence[ScoreRef]) -> dict[str, list]:
    """What a Dask worker runs: score the scenarios ``refs`` with ``engine``; returns ``{"records", "errors"}``.

    Reads each scenario at its offset (:func:`niva.data.tfrecord.read_record_at`, checksums verified); a record
    that cannot be read is an error of that scenario, the others are scored. The official engine is loaded once per
    process (the pool's initializer, :func:`niva.wosac.official.load_worker`)."""
    from niva.data.tfrecord import read_record_at

    errors: list[dict[str, str]] = []
    batch: list[tuple[str, bytes, str, str]] = []
    for sid, data_path, index, offset, rollout_path, fp in refs:
        try:
            batch.append((sid, read_record_at(data_path, offset, index), rollout_path, fp))
        except (OSError, ValueError) as exc:
            errors.append({"scenario_id": sid, "engine": engine, "error": f"scenario {sid}: {exc}"})
    records: list[dict[str, Any]] = []
    with _GROUP_LOCK:
        if config_key not in _GROUP_CONFIGS:  # a long-lived worker may serve jobs of several configs
            _GROUP_CONFIGS[config_key] = load_metrics_config(config_key)
        config = _GROUP_CONFIGS[config_key]
        if engine == "fast":
            records, errs = _fast_score_batch(batch, config)
            errors.extend(errs)
            for rec in records:
                rec["worker_pid"] = os.getpid()
        else:
            from niva.wosac.official import _worker_score

            for sid, payload, rollout_path, fp in batch:
                try:
                    rec = _worker_score(payload, rollout_path, config)
                except Exception as exc:  # noqa: BLE001 - one bad scenario must not fail its group
                    errors.append({"scenario_id": sid, "engine": "official", "error": str(exc)})
                    continue
                rec["rollout_fingerprint"] = fp
                rec["engine"] = "official"
                records.append(rec)
    return {"records": records, "errors": errors}


def _run_distributed(engine: str, refs: Sequence[ScoreRef], store: ScoreStore, config_key: str,
                     executor: Executor, bar, errors: list[dict[str, str]]) -> None:
    """Every group of ``refs`` as one task on the cluster; this process appends the records they return."""
    from concurrent.futures import as_completed

    from niva.wosac.official import load_worker

    initializer, initargs = (None, ()) if engine == "fast" else (load_worker, (config_key, 1))
    pool = executor.pool(1, initializer=initializer, initargs=initargs, role="score", name=f"score-{engine}")
    # Groups of up to FAST_BATCH / DASK_OFFICIAL_GROUP scenarios, smaller when that leaves workers idle (a small
    # job). The fast engine's figures do not depend on how scenarios are batched (bit for bit: tested), so this
    # changes no number.
    cap = FAST_BATCH if engine == "fast" else DASK_OFFICIAL_GROUP
    size = max(1, min(cap, math.ceil(len(refs) / pool.slots)))
    groups = [list(refs[i : i + size]) for i in range(0, len(refs), size)]
    with _closing(pool, store):
        futures = {pool.submit(score_group, engine, config_key, group,
                               label=f"{engine} scoring of {len(group)} scenario(s) from {group[0][0]}"): group
                   for group in groups}
        for future in as_completed(futures):
            group = futures[future]
            try:
                result = future.result()
            except TaskFailed as exc:
                log.error("%s", exc)
                result = {"records": [], "errors": [{"scenario_id": ref[0], "engine": engine, "error": str(exc)}
                                                    for ref in group]}
            for rec in result["records"]:
                store.append(rec)
                bar.update(1)
            for err in result["errors"]:
                errors.append(err)
                bar.update(1)


def score_dataset(
    rollouts_dir: str | os.PathLike,
    data: str | os.PathLike | Sequence[str | os.PathLike],
    config: str | os.PathLike = "2024",
    engine: str = "official",
    workers: int = 1,
    store_dir: str | os.PathLike | None = None,
    max_scenarios: int | None = None,
    official_sample: float | None = None,
    sample_seed: int = 0,
    progress: bool = True,
    skip_corrupt: bool = False,
    executor: Executor | None = None,
) -> ScoringResult:
    """Score every scenario of ``data`` that has ``<rollouts_dir>/<scenario_id>.binproto``; resumable.

    ``official_sample`` (engine 'both' only): re-score only this fraction (at least 2 scenarios) with the official
    engine - the fast engine's parity evidence for large runs; None re-scores all. ``skip_corrupt``: corrupt records
    of ``data`` are logged and skipped (neither scored nor counted as missing) instead of raising. ``executor``:
    None / local runs as always (``workers`` official processes here); a distributed one scores groups of scenarios
    on its cluster (see the module doc).
    """
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {ENGINES}, not {engine!r}")
    start = time.perf_counter()
    rollouts_dir = Path(rollouts_dir)
    files = rollout_files(rollouts_dir)
    store_dir = Path(store_dir) if store_dir is not None else rollouts_dir.parent / "scoring"
    tag = config_tag(config)
    config_key = str(config) if str(config) in NAMED_CONFIGS else str(resolve_config_path(config))
    load_metrics_config(config_key)  # fail now, not in a worker, on a bad config
    engines = ["fast", "official"] if engine == "both" else [engine]
    if "fast" in engines:
        load_fast_engine()

    from niva.data.womd import expand_paths

    # One pass over the data: which scenarios to score (in data order), which have no rollouts, and which files
    # hold them (the scoring passes below read only those).
    distributed = executor is not None and executor.distributed
    paths = expand_paths(data)
    selected: list[str] = []
    missing: list[str] = []
    seen: set[str] = set()
    needed_files: list[Path] = []
    duplicates: list[str] = []
    located: dict[str, tuple[str, int, int]] = {}  # distributed: sid -> (absolute data file, record index, offset)
    for path, index, offset, scenario in _located_scenarios(paths, skip_corrupt):
        sid = scenario.scenario_id
        if sid in seen:
            duplicates.append(sid)  # scored once: a scenario present twice in the data would count double
            continue
        seen.add(sid)
        if sid not in files:
            missing.append(sid)
            continue
        selected.append(sid)
        if distributed:
            located[sid] = (str(Path(path).resolve()), index, offset)
        if not needed_files or needed_files[-1] != path:
            needed_files.append(path)
        if max_scenarios is not None and len(selected) >= max_scenarios:
            break  # scenarios past the cap are neither scored nor counted as missing
    if duplicates:
        warnings.warn(f"{len(duplicates)} scenario id(s) occur more than once in {data!r} (scored once): "
                      f"{duplicates[:5]}", stacklevel=2)
    unmatched = [] if max_scenarios is not None else sorted(set(files) - seen)
    fingerprints = {sid: rollout_fingerprint(files[sid]) for sid in selected}
    if engine == "both" and official_sample is not None:
        k = min(len(selected), max(2, round(official_sample * len(selected))))
        official_ids = set(random.Random(sample_seed).sample(selected, k))
    else:
        official_ids = set(selected)

    errors: list[dict[str, str]] = []
    by_engine: dict[str, list[dict[str, Any]]] = {}
    n_resumed: dict[str, int] = {}
    stores: dict[str, str] = {}
    wanted_ids = set(selected)
    for eng in engines:
        store = ScoreStore(store_dir / f"{eng}-{tag}.jsonl")
        stores[eng] = str(store.path)
        targets = official_ids if eng == "official" else wanted_ids
        todo = {sid for sid in targets if store.done(sid, fingerprints[sid]) is None}
        n_resumed[eng] = len(targets) - len(todo)

        def tasks(todo=todo) -> Iterator[tuple[str, bytes, Path, str]]:
            remaining = set(todo)
            for _, scenario in iter_scenarios(needed_files, skip_corrupt):
                sid = scenario.scenario_id
                if sid in remaining:
                    remaining.discard(sid)
                    yield sid, scenario.SerializeToString(), files[sid], fingerprints[sid]
                    if not remaining:
                        return

        bar = _progress(len(targets), f"score[{eng}]", progress)
        bar.update(n_resumed[eng])
        try:
            if todo and distributed:
                refs = [(sid, *located[sid], str(files[sid].resolve()), fingerprints[sid])
                        for sid in selected if sid in todo]
                _run_distributed(eng, refs, store, config_key, executor, bar, errors)
            elif todo:
                if eng == "official":
                    _run_official(tasks(), store, config_key, workers, bar, errors)
                else:
                    _run_fast(tasks(), store, config_key, bar, errors)
        finally:
            bar.close()
            store.close()
        order = {sid: i for i, sid in enumerate(selected)}
        by_engine[eng] = sorted(
            (r for sid, r in store.records.items() if sid in targets and store.done(sid, fingerprints[sid])),
            key=lambda r: order[r["scenario_id"]],
        )

    parity = None
    if engine == "both":
        from niva.wosac.fast.parity import compare  # the fast engine's tolerances (tests/wosac/test_fast_parity.py)

        verdict = compare(by_engine["official"], by_engine["fast"])
        parity = {
            "reference": "official",
            "n_scenarios_compared": verdict["n_scenarios"],
            "official_sample": official_sample,
            "max_abs_diff": {f: {"max_abs_diff": v["max_abs_diff"], "scenario_id": v["scenario_id"]}
                             for f, v in verdict["fields"].items()},
            "tolerance": {f: v["tolerance"] for f, v in verdict["fields"].items()},
            "over_tolerance": sorted(f for f, v in verdict["fields"].items() if not v["ok"]),
            "within_tolerance": verdict["ok"],
        }
    if engine == "official" or (engine == "both" and official_sample is None):
        reported, reported_engine = by_engine["official"], "official"
    else:
        reported, reported_engine = by_engine["fast"], "fast"
    return ScoringResult(
        records=reported, engine=reported_engine, by_engine=by_engine, parity=parity, errors=errors,
        missing_rollouts=missing, unmatched_rollouts=unmatched, n_resumed=n_resumed,
        wall_seconds=time.perf_counter() - start, stores=stores,
    )
