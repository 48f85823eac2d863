"""The preprocessed scenario cache: ``niva preprocess`` (resumable, parallel) and ``ScenarioCache``, the PyTorch
``Dataset`` reading it. The file format itself is :mod:`niva.data.cache_file`.

A cache directory holds one ``<source shard name>.nsc`` per source shard and ``manifest.json`` (format version,
map spacing, counts, source files with sizes and mtimes). A shard whose cache file was built from the same source
(size, mtime), format version and map spacing is skipped on rerun; ``manifest.json`` is written last, atomically.
"""

from __future__ import annotations

import json
import os
from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np
from torch.utils.data import Dataset

from niva.atomic import atomic_write_text, remove_stale_temps
from niva.data.cache_file import (  # noqa: F401  (re-exported: one import site for users)
    CACHE_FORMAT,
    CACHE_SUFFIX,
    CACHE_VERSION,
    MANIFEST,
    CacheError,
    CacheVersionError,
    ShardReader,
    ShardWriter,
    _build_shard_star,
    _entry,
    build_shard,
    cache_name,
    flatten,
    is_complete,
    read_header,
    source_info,
    unflatten,
)
from niva.data.scenario import ScenarioArrays
from niva.procs import watch_parent


def load_manifest(cache_dir: str | os.PathLike) -> dict[str, Any]:
    """The manifest of a cache directory, checked for format and version."""
    cache_dir = Path(cache_dir)
    path = cache_dir / MANIFEST
    if not path.is_file():
        raise CacheError(
            f"{path} not found: {cache_dir} is not a finished niva cache (run `niva preprocess --data GLOB "
            f"--out {cache_dir}`; an interrupted run resumes where it stopped)"
        )
    manifest = json.loads(path.read_text())
    if manifest.get("format") != CACHE_FORMAT or manifest.get("version") != CACHE_VERSION:
        raise CacheVersionError(
            f"{path}: cache format {manifest.get('format')!r} version {manifest.get('version')!r}, but this niva "
            f"reads {CACHE_FORMAT!r} version {CACHE_VERSION}: rebuild with `niva preprocess --out {cache_dir}`"
        )
    return manifest


class ScenarioCache(Dataset):
    """A PyTorch ``Dataset`` of :class:`ScenarioArrays` read from a ``niva preprocess`` directory.

    Index ``i`` runs over the shards in manifest order, scenarios in file order. Shards are memory-mapped on first
    use and kept in a small LRU (``max_open_shards``); safe to use with ``DataLoader`` workers (open maps are not
    pickled). ``map_spacing`` is the map resampling the cache was built with (0 = original points).
    """

    def __init__(self, cache_dir: str | os.PathLike, max_open_shards: int = 8):
        self.cache_dir = Path(cache_dir)
        self.manifest = load_manifest(self.cache_dir)
        self.map_spacing = float(self.manifest["map_spacing"])
        self.shards = self.manifest["shards"]
        counts = np.array([s["num_scenarios"] for s in self.shards], np.int64)
        self.offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        self.max_open_shards = max_open_shards
        self._open: OrderedDict[int, ShardReader] = OrderedDict()

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def locate(self, index: int) -> tuple[int, int]:
        """(shard number, index within the shard) of dataset index ``index``."""
        if index < 0:
            index += len(self)
        if not 0 <= index < len(self):
            raise IndexError(f"scenario index {index} out of range [0, {len(self)})")
        shard = int(np.searchsorted(self.offsets, index, side="right") - 1)
        return shard, index - int(self.offsets[shard])

    def _reader(self, shard: int) -> ShardReader:
        reader = self._open.get(shard)
        if reader is not None:
            self._open.move_to_end(shard)
            return reader
        entry = self.shards[shard]
        path = self.cache_dir / entry["cache_file"]
        if not path.is_file():
            raise CacheError(f"{path} is listed in {self.cache_dir / MANIFEST} but missing; rerun niva preprocess")
        reader = ShardReader(path)
        if len(reader) != entry["num_scenarios"] or reader.header.get("map_spacing") != self.map_spacing:
            raise CacheVersionError(f"{path} does not match {self.cache_dir / MANIFEST}; rerun niva preprocess")
        self._open[shard] = reader
        while len(self._open) > self.max_open_shards:
            _, old = self._open.popitem(last=False)
            old.close()
        return reader

    def __getitem__(self, index: int) -> ScenarioArrays:
        shard, local = self.locate(int(index))
        return self._reader(shard)[local]

    def scenario_ids(self) -> list[str]:
        """Every scenario id in dataset order (from the shard headers)."""
        ids: list[str] = []
        for entry in self.shards:
            ids.extend(read_header(self.cache_dir / entry["cache_file"])["scenario_ids"])
        return ids

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_open"] = OrderedDict()
        return state


def preprocess(
    sources: list[Path],
    out_dir: str | os.PathLike,
    workers: int = 1,
    map_spacing: float = 1.0,
    skip_corrupt: bool = False,
    progress: bool = True,
) -> dict[str, Any]:
    """Build (or resume) a cache in ``out_dir`` from ``sources``; writes and returns ``manifest.json``."""
    import multiprocessing
    import time

    from niva.progress import progress_bar

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    names = [cache_name(s) for s in sources]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise CacheError(f"several inputs share the file name(s) {dupes}: preprocess them into separate --out dirs")
    entries: dict[str, dict[str, Any]] = {}
    jobs = []
    for s in sources:  # complete shards are recognised here, so a finished cache starts no workers
        target = out_dir / cache_name(s)
        if is_complete(target, source_info(s), float(map_spacing)):
            entries[target.name] = _entry(target, read_header(target), reused=True)
        else:
            jobs.append((str(s), str(out_dir), float(map_spacing), skip_corrupt))
    started = time.time()
    remove_stale_temps(out_dir, CACHE_SUFFIX)  # left by a killed run
    bar = progress_bar(total=len(sources), initial=len(entries), unit="shard", desc="preprocess", disable=not progress,
                       dynamic_ncols=True)
    scenarios = sum(e["num_scenarios"] for e in entries.values())
    pool = None
    try:
        if workers <= 1 or len(jobs) <= 1:
            results = map(_build_shard_star, jobs)
        else:
            # watch_parent: a killed preprocess must not leave its workers running (niva.procs)
            pool = multiprocessing.get_context("spawn").Pool(min(workers, len(jobs)), initializer=watch_parent,
                                                             initargs=(os.getpid(),))
            results = pool.imap_unordered(_build_shard_star, jobs)
        for entry in results:
            entries[entry["cache_file"]] = entry
            scenarios += entry["num_scenarios"]
            bar.update(1)
            bar.set_postfix(scenarios=scenarios, refresh=False)
        if pool is not None:
            pool.close()
            pool.join()
    finally:
        bar.close()
        if pool is not None:
            pool.terminate()
    ordered = [entries[n] for n in names]
    manifest = {
        "format": CACHE_FORMAT,
        "version": CACHE_VERSION,
        "map_spacing": float(map_spacing),
        "num_shards": len(ordered),
        "num_scenarios": sum(e["num_scenarios"] for e in ordered),
        "num_skipped_records": sum(len(e["skipped"]) - e["damaged_regions"] for e in ordered),
        "num_damaged_regions": sum(e["damaged_regions"] for e in ordered),
        "num_bytes_lost": sum(e["bytes_lost"] for e in ordered),
        "num_reused_shards": sum(e["reused"] for e in ordered),
        "seconds": round(time.time() - started, 3),
        "shards": [{k: v for k, v in e.items() if k != "reused"} for e in ordered],
    }
    atomic_write_text(out_dir / MANIFEST, json.dumps(manifest, indent=1))
    manifest["reused"] = [e["cache_file"] for e in ordered if e["reused"]]
    return manifest
