"""WOMD file access: shard globs, the WOMD directory layout and streaming ``Scenario`` reading.

WOMD's "scenario" format is TFRecord files of serialised ``scenario_pb2.Scenario`` protos, laid out as
``DIR/{training,validation,testing}/<split>.tfrecord-NNNNN-of-NNNNN``. Reading streams one record at a time
through :mod:`niva.data.tfrecord` (plain or GZIP) and parses with protobuf alone (no TensorFlow). Corrupt data
is one rule for every job: raise naming file and record index, or with ``skip_corrupt`` log, count and read on.
"""

from __future__ import annotations

import glob
import logging
import os
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

from google.protobuf.message import DecodeError
from waymo_open_dataset.protos import scenario_pb2

from niva.data.scenario import ScenarioArrays, ScenarioFormatError, scenario_from_proto, validate_scenario
from niva.data.tfrecord import CorruptRecordError, iter_record_spans

log = logging.getLogger(__name__)

SPLITS = ("training", "validation", "testing")
_SPLIT_ALIASES = {"train": "training", "val": "validation", "valid": "validation", "test": "testing"}
_GLOB_CHARS = set("*?[")


class ScenarioParseError(CorruptRecordError):
    """A record's checksums are fine but its payload is not a ``Scenario`` proto."""


class InvalidScenarioError(CorruptRecordError):
    """A record parses as a ``Scenario`` but is not one the jobs can use (its message names the field)."""


def expand_paths(glob_or_paths: str | os.PathLike | Iterable[str | os.PathLike]) -> list[Path]:
    """Resolve a glob, a file, a directory (its ``*.tfrecord*`` files), a comma-separated string of these, or a
    list of these, into files (each glob/directory sorted, the given order kept, duplicates dropped).

    Raises ``FileNotFoundError`` naming the pattern when something matches nothing, so a typo in ``--data``
    fails at once instead of producing an empty run.
    """
    if isinstance(glob_or_paths, str):
        items: list = [part for part in glob_or_paths.split(",") if part]
    elif isinstance(glob_or_paths, os.PathLike):
        items = [glob_or_paths]
    else:
        items = list(glob_or_paths)
    out: list[Path] = []
    for item in items:
        text = os.path.expanduser(str(item))
        if _GLOB_CHARS & set(text):
            matches = sorted(Path(m) for m in glob.glob(text, recursive=True) if os.path.isfile(m))
            if not matches:
                raise FileNotFoundError(f"no files match {text!r}")
        elif os.path.isdir(text):
            matches = sorted(p for p in Path(text).iterdir() if p.is_file() and ".tfrecord" in p.name)
            if not matches:
                raise FileNotFoundError(f"directory {text!r} holds no *.tfrecord* files")
        elif os.path.isfile(text):
            matches = [Path(text)]
        else:
            raise FileNotFoundError(f"no such file: {text!r}")
        out.extend(matches)
    seen: set[Path] = set()
    return [p for p in out if not (p in seen or seen.add(p))]


def split_glob(womd_dir: str | os.PathLike, split: str) -> str:
    """The glob of one split's shards in a WOMD download, e.g. ``split_glob(DIR, "validation")``.

    Accepts the WOMD folder names (training, validation, testing) and the short forms train/val/test.
    """
    name = _SPLIT_ALIASES.get(split, split)
    if name not in SPLITS:
        raise ValueError(f"unknown split {split!r}; choose from {', '.join(SPLITS)} (or train/val/test)")
    return os.path.join(os.fspath(womd_dir), name, "*.tfrecord-*-of-*")


def iter_file_scenarios(
    path: str | os.PathLike,
    skip_corrupt: bool = False,
    on_skip: Callable[[CorruptRecordError], None] | None = None,
) -> Iterator[scenario_pb2.Scenario]:
    """Stream the scenarios of one file (see :func:`iter_indexed_scenarios` for the corrupt-record rules)."""
    for _, scenario in iter_indexed_scenarios(path, skip_corrupt, on_skip):
        yield scenario


def _skip(err: CorruptRecordError, on_skip: Callable[[CorruptRecordError], None] | None) -> None:
    kind = "damaged data" if err.is_damaged_region else \
        "invalid scenario" if isinstance(err, InvalidScenarioError) else "corrupt record"
    log.warning("skipping %s: %s", kind, err)
    if on_skip is not None:
        on_skip(err)


def iter_indexed_scenarios(
    path: str | os.PathLike,
    skip_corrupt: bool = False,
    on_skip: Callable[[CorruptRecordError], None] | None = None,
    start_offset: int = 0,
    start_index: int = 0,
) -> Iterator[tuple[int, scenario_pb2.Scenario]]:
    """Stream ``(record index in the file, scenario)`` pairs of one file.

    Without ``skip_corrupt`` the first corrupt record raises a :class:`CorruptRecordError` naming the file and
    record index. With it, each is logged, passed to ``on_skip`` (to count them) and reading goes on: a record
    with a bad payload checksum, or one framed correctly that does not parse as a Scenario, is skipped alone; a
    corrupt length loses the bytes up to the next valid record header, a truncated tail the rest of the file
    (those errors carry ``bytes_lost``; see :func:`niva.data.tfrecord.iter_indexed_records`). The protos are not
    validated: :func:`iter_scenario_arrays` does that. ``start_offset`` / ``start_index``: begin at that record of a
    plain file (:func:`niva.data.tfrecord.scan_record_offsets`).
    """
    for index, _, scenario in iter_located_scenarios(path, skip_corrupt, on_skip, start_offset, start_index):
        yield index, scenario


def iter_located_scenarios(
    path: str | os.PathLike,
    skip_corrupt: bool = False,
    on_skip: Callable[[CorruptRecordError], None] | None = None,
    start_offset: int = 0,
    start_index: int = 0,
) -> Iterator[tuple[int, int, scenario_pb2.Scenario]]:
    """``(record index, record offset, scenario)``: :func:`iter_indexed_scenarios` plus where each record starts
    (for :func:`niva.data.tfrecord.read_record_at`)."""
    on_corrupt = (lambda err: _skip(err, on_skip)) if skip_corrupt else None
    for index, offset, payload in iter_record_spans(path, on_corrupt=on_corrupt, start_offset=start_offset,
                                                    start_index=start_index):
        scenario = scenario_pb2.Scenario()
        try:
            scenario.ParseFromString(payload)
        except DecodeError as exc:
            err = ScenarioParseError(path, index, f"not a Scenario proto ({exc})")
            if not skip_corrupt:
                raise err from exc
            _skip(err, on_skip)
            continue
        yield index, offset, scenario


def iter_checked_scenarios(
    path: str | os.PathLike,
    skip_corrupt: bool = False,
    on_skip: Callable[[CorruptRecordError], None] | None = None,
    require_sim_agents: bool = False,
    start_offset: int = 0,
    start_index: int = 0,
) -> Iterator[tuple[int, scenario_pb2.Scenario, ScenarioArrays]]:
    """Stream ``(record index, proto, arrays)`` for the valid scenarios of one file.

    Each proto is converted (:func:`~niva.data.scenario.scenario_from_proto`) and validated
    (:func:`~niva.data.scenario.validate_scenario`) as it is read, so a bad scenario is reported with its file and
    record index like a corrupt record (an :class:`InvalidScenarioError`: raised, or skipped with ``skip_corrupt``)
    instead of failing later in a job that cannot say where it came from. ``start_offset`` / ``start_index``: begin
    at that record of a plain file (a distributed rollout task's part of a shard).
    """
    for index, proto in iter_indexed_scenarios(path, skip_corrupt, on_skip, start_offset, start_index):
        try:
            arrays = scenario_from_proto(proto)
            validate_scenario(arrays, require_sim_agents)
        except ScenarioFormatError as exc:
            err = InvalidScenarioError(path, index, str(exc))
            if not skip_corrupt:
                raise err from exc
            _skip(err, on_skip)
            continue
        yield index, proto, arrays


def iter_scenario_arrays(
    path: str | os.PathLike,
    skip_corrupt: bool = False,
    on_skip: Callable[[CorruptRecordError], None] | None = None,
    require_sim_agents: bool = False,
) -> Iterator[tuple[int, ScenarioArrays]]:
    """Stream ``(record index, ScenarioArrays)`` for the valid scenarios of one file (see
    :func:`iter_checked_scenarios`): what inspect, preprocess and rollout read."""
    for index, _, arrays in iter_checked_scenarios(path, skip_corrupt, on_skip, require_sim_agents):
        yield index, arrays


def read_scenarios(
    paths: str | os.PathLike | Iterable[str | os.PathLike],
    skip_corrupt: bool = False,
    on_skip: Callable[[CorruptRecordError], None] | None = None,
) -> Iterator[scenario_pb2.Scenario]:
    """Stream ``scenario_pb2.Scenario`` messages from files or globs (see :func:`expand_paths`), in file order."""
    for path in expand_paths(paths):
        yield from iter_file_scenarios(path, skip_corrupt=skip_corrupt, on_skip=on_skip)
