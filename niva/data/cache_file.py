"""The cache file format of ``niva preprocess``: one memory-mappable file per source shard (no torch here, so
preprocessing workers start fast; the ``Dataset`` and the job live in :mod:`niva.data.cache`).

Why a custom file: training reads scenarios in random order from hundreds of shards, so a shard must give one
scenario without decoding the others (``.npz`` decodes whole arrays; pickle is unsafe and version-fragile). A cache
file is raw little-endian arrays, scenario after scenario, then an int64 index ``[S, n_fields, 3]`` (byte offset and
up to two dims per field), a JSON header (format version, field schema, source file size/mtime, map spacing,
scenario ids) and a fixed footer. Reading a scenario = slicing a memory map.

Layout of a ``.nsc`` file::

    MAGIC | scenario blocks (8-byte aligned arrays) | index int64 [S, F, 3] | header JSON | footer
    footer = uint64 index_offset, uint64 header_offset, uint64 header_len, MAGIC
"""

from __future__ import annotations

import dataclasses
import functools
import json
import mmap
import os
import struct
import typing
from pathlib import Path
from typing import Any

import numpy as np

from niva.atomic import AtomicFile
from niva.data.scenario import ScenarioArrays
from niva.errors import NivaError

CACHE_FORMAT = "niva-scenario-cache"
CACHE_VERSION = 1
CACHE_SUFFIX = ".nsc"
MANIFEST = "manifest.json"
MAGIC = b"NIVASC\x00\x01"
_FOOTER = struct.Struct("<QQQ8s")
_ALIGN = 8


class CacheError(RuntimeError, NivaError):
    """The cache directory or one of its files is missing, foreign, stale or corrupt."""


class CacheVersionError(CacheError):
    """The cache was written by another cache format version or with other settings."""


# ------------------------------------------------------------------------------------------- (un)flattening

def _schema(cls=ScenarioArrays, prefix: str = "") -> list[tuple[str, type]]:
    """(dotted field name, python type) of every leaf, in a fixed order (the on-disk field order)."""
    hints = typing.get_type_hints(cls)
    out: list[tuple[str, type]] = []
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        if dataclasses.is_dataclass(hint):
            out.extend(_schema(hint, f"{prefix}{f.name}."))
        else:
            out.append((prefix + f.name, hint))
    return out


FIELDS = _schema()


def flatten(arrays: ScenarioArrays) -> dict[str, np.ndarray]:
    """Every leaf of ``arrays`` as a numpy array keyed by dotted name (strings as uint8 UTF-8)."""
    out = {}
    for name, hint in FIELDS:
        value: Any = arrays
        for part in name.split("."):
            value = getattr(value, part)
        if hint is str:
            value = np.frombuffer(value.encode("utf-8"), np.uint8)
        out[name] = np.array(value, dtype=_DTYPES.get(name), order="C")
    return out


@functools.lru_cache(maxsize=None)
def _hinted_fields(cls) -> tuple[tuple[str, Any], ...]:
    hints = typing.get_type_hints(cls)
    return tuple((f.name, hints[f.name]) for f in dataclasses.fields(cls))


def unflatten(flat: dict[str, np.ndarray]) -> ScenarioArrays:
    """Inverse of :func:`flatten`."""

    def build(cls, prefix: str):
        kwargs = {}
        for fname, hint in _hinted_fields(cls):
            key = prefix + fname
            if dataclasses.is_dataclass(hint):
                kwargs[fname] = build(hint, key + ".")
            elif hint is str:
                kwargs[fname] = flat[key].tobytes().decode("utf-8")
            elif hint is int:
                kwargs[fname] = int(flat[key])
            elif hint is float:
                kwargs[fname] = float(flat[key])
            else:
                kwargs[fname] = flat[key]
        return cls(**kwargs)

    return build(ScenarioArrays, "")


# Scalars get fixed dtypes so every scenario of a file shares one schema.
_DTYPES = {name: (np.int64 if hint is int else np.float64) for name, hint in FIELDS if hint in (int, float)}


# --------------------------------------------------------------------------------------------------- writing


class ShardWriter:
    """Streams scenarios into one cache file atomically (:class:`niva.atomic.AtomicFile`, fsynced): renamed into
    place by :meth:`close`."""

    def __init__(self, path: str | os.PathLike, header: dict[str, Any]):
        self.path = Path(path)
        self.header = dict(header)
        self.out = AtomicFile(self.path, fsync=True)
        self.file = self.out.file
        self.file.write(MAGIC)
        self.rows: list[np.ndarray] = []
        self.dtypes: dict[str, str] = {}
        self.ndims: dict[str, int] = {}
        self.scenario_ids: list[str] = []

    def _align(self) -> None:
        pad = -self.file.tell() % _ALIGN
        if pad:
            self.file.write(b"\0" * pad)

    def add(self, arrays: ScenarioArrays) -> None:
        flat = flatten(arrays)
        row = np.zeros((len(FIELDS), 3), np.int64)
        for k, (name, _) in enumerate(FIELDS):
            a = flat[name]
            dtype = a.dtype.newbyteorder("<").str
            if self.dtypes.setdefault(name, dtype) != dtype or self.ndims.setdefault(name, a.ndim) != a.ndim:
                raise CacheError(f"{self.path}: field {name} changes dtype/rank between scenarios")
            if a.ndim > 2:
                raise CacheError(f"{self.path}: field {name} has {a.ndim} dims (at most 2 supported)")
            self._align()
            row[k, 0] = self.file.tell()
            row[k, 1 : 1 + a.ndim] = a.shape
            self.file.write(a.astype(dtype, copy=False).tobytes())
        self.rows.append(row)
        self.scenario_ids.append(arrays.scenario_id)

    def close(self) -> Path:
        self._align()
        index_offset = self.file.tell()
        index = np.stack(self.rows) if self.rows else np.zeros((0, len(FIELDS), 3), np.int64)
        self.file.write(index.astype("<i8").tobytes())
        header = dict(self.header)
        header.update(
            format=CACHE_FORMAT,
            version=CACHE_VERSION,
            num_scenarios=len(self.rows),
            fields=[
                {"name": name, "dtype": self.dtypes.get(name, "|u1"), "ndim": self.ndims.get(name, 0)}
                for name, _ in FIELDS
            ],
            scenario_ids=self.scenario_ids,
        )
        blob = json.dumps(header).encode("utf-8")
        header_offset = self.file.tell()
        self.file.write(blob)
        self.file.write(_FOOTER.pack(index_offset, header_offset, len(blob), MAGIC))
        return self.out.commit()

    def abort(self) -> None:
        self.out.abort()

    def __enter__(self) -> "ShardWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


# --------------------------------------------------------------------------------------------------- reading


def read_header(path: str | os.PathLike) -> dict[str, Any]:
    """The JSON header of a cache file (cheap: reads only the footer and header)."""
    path = Path(path)
    with open(path, "rb") as f:
        size = f.seek(0, os.SEEK_END)
        if size < len(MAGIC) + _FOOTER.size:
            raise CacheError(f"{path}: too small to be a niva cache file ({size} bytes)")
        f.seek(size - _FOOTER.size)
        _, header_offset, header_len, magic = _FOOTER.unpack(f.read(_FOOTER.size))
        if magic != MAGIC or header_offset + header_len > size:
            raise CacheError(f"{path}: not a niva cache file (bad footer); delete it and rerun niva preprocess")
        f.seek(header_offset)
        return json.loads(f.read(header_len).decode("utf-8"))


class ShardReader:
    """Random access to the scenarios of one cache file through a read-only memory map."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.header = read_header(self.path)
        if self.header.get("format") != CACHE_FORMAT or self.header.get("version") != CACHE_VERSION:
            raise CacheVersionError(
                f"{self.path}: cache format {self.header.get('format')} v{self.header.get('version')}, this niva "
                f"reads {CACHE_FORMAT} v{CACHE_VERSION}; rebuild it with niva preprocess"
            )
        names = [f["name"] for f in self.header["fields"]]
        if names != [name for name, _ in FIELDS]:
            raise CacheVersionError(f"{self.path}: field schema differs from this niva's; rebuild with niva preprocess")
        self.fields = self.header["fields"]
        with open(self.path, "rb") as f:
            self.mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        index_offset, _, _, _ = _FOOTER.unpack(self.mm[-_FOOTER.size :])
        n = self.header["num_scenarios"]
        self.index = np.frombuffer(self.mm, "<i8", n * len(FIELDS) * 3, index_offset).reshape(n, len(FIELDS), 3).copy()

    def __len__(self) -> int:
        return self.header["num_scenarios"]

    def __getitem__(self, i: int) -> ScenarioArrays:
        if not 0 <= i < len(self):
            raise IndexError(f"{self.path}: scenario {i} out of range [0, {len(self)})")
        flat = {}
        for k, field in enumerate(self.fields):
            offset, d0, d1 = (int(v) for v in self.index[i, k])
            shape = (d0, d1)[: field["ndim"]]
            dtype = np.dtype(field["dtype"])
            count = int(np.prod(shape)) if shape else 1
            # copy: the caller owns its arrays (writable, valid after the map closes)
            flat[field["name"]] = np.frombuffer(self.mm, dtype, count, offset).reshape(shape).astype(
                dtype.newbyteorder("="), copy=True)
        return unflatten(flat)

    def close(self) -> None:
        try:
            self.mm.close()
        except BufferError:  # a view is still alive somewhere; the map closes when it is collected
            pass


# ------------------------------------------------------------------------------------------------ preprocessing


def source_info(path: str | os.PathLike) -> dict[str, Any]:
    """What identifies a source shard's content for resuming: absolute path, size, mtime."""
    st = os.stat(path)
    return {"path": str(Path(path).resolve()), "size": st.st_size, "mtime_ns": st.st_mtime_ns}


def cache_name(source: str | os.PathLike) -> str:
    return Path(source).name + CACHE_SUFFIX


def is_complete(cache_file: Path, source: dict[str, Any], map_spacing: float) -> bool:
    """True when ``cache_file`` exists, is whole, and was built by this format from this exact source and spacing.

    Whole: the footer, the header and the scenario index must fill the file's tail exactly as the writer left them
    (a file cut short, or with bytes appended, fails). A damaged file is not reused: a warning names it
    ("X.nsc is damaged (N bytes, ...): rebuilding it") and the caller builds it again.
    """
    import logging

    cache_file = Path(cache_file)
    if not cache_file.is_file():
        return False
    size = cache_file.stat().st_size
    try:
        header = read_header(cache_file)
        with open(cache_file, "rb") as f:
            magic = f.read(len(MAGIC))
            f.seek(size - _FOOTER.size)
            index_offset, header_offset, header_len, _ = _FOOTER.unpack(f.read(_FOOTER.size))
        expected = header_offset + header_len + _FOOTER.size
        index_end = index_offset + 8 * 3 * len(header.get("fields", FIELDS)) * int(header.get("num_scenarios", -1))
        if magic != MAGIC:
            reason = f"{size} bytes, no cache magic at its start"
        elif expected != size:
            reason = f"{size} bytes, expected {expected}"
        elif index_end != header_offset:
            reason = f"{size} bytes, its scenario index does not end where its header starts"
        else:
            reason = None
    except (CacheError, ValueError, OSError, struct.error) as exc:
        reason = f"{size} bytes, " + ("no footer: cut short?" if "bad footer" in str(exc) or "too small" in str(exc)
                                      else f"unreadable header: {type(exc).__name__}")
    if reason is not None:
        logging.getLogger(__name__).warning("%s is damaged (%s): rebuilding it", cache_file, reason)
        return False
    src = header.get("source", {})
    return (
        header.get("format") == CACHE_FORMAT
        and header.get("version") == CACHE_VERSION
        and header.get("map_spacing") == map_spacing
        and src.get("size") == source["size"]
        and src.get("mtime_ns") == source["mtime_ns"]
    )


def build_shard(source_path: str, out_dir: str, map_spacing: float, skip_corrupt: bool) -> dict[str, Any]:
    """Convert one source shard into its cache file (worker entry point). Returns the shard's manifest entry."""
    from niva.data.scenario import resample_polylines
    from niva.data.tfrecord import SkipTally
    from niva.data.womd import iter_scenario_arrays

    source = source_info(source_path)
    target = Path(out_dir) / cache_name(source_path)
    if is_complete(target, source, map_spacing):
        header = read_header(target)
        return _entry(target, header, reused=True)
    skipped = SkipTally()
    header = {"source": source, "map_spacing": map_spacing}
    with ShardWriter(target, header) as writer:
        for _, arrays in iter_scenario_arrays(source_path, skip_corrupt, skipped):
            writer.add(arrays.replace(map=resample_polylines(arrays.map, map_spacing)))
        writer.header["skipped"] = skipped.messages
        if skipped.regions:  # only then, so the cache of an intact shard is unchanged
            writer.header["lost"] = {"regions": skipped.regions, "bytes": skipped.bytes_lost}
    return _entry(target, read_header(target), reused=False)


def _entry(target: Path, header: dict[str, Any], reused: bool) -> dict[str, Any]:
    return {
        "cache_file": target.name,
        "source": header["source"],
        "num_scenarios": header["num_scenarios"],
        "skipped": header.get("skipped", []),  # one message per skipped record or damaged region
        "damaged_regions": header.get("lost", {}).get("regions", 0),
        "bytes_lost": header.get("lost", {}).get("bytes", 0),
        "reused": reused,
    }


def _build_shard_star(job: tuple) -> dict[str, Any]:
    return build_shard(*job)
