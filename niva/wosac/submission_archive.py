"""The archive the WOSAC leaderboard accepts: a tar.gz of ``submission.binproto-NNNNN-of-NNNNN`` shards, each a
``SimAgentsChallengeSubmission`` carrying the metadata and a share of the scenarios.

:func:`package_submission` writes one from per-scenario rollout files (each refused on the same check as the
validator's, :func:`niva.wosac.submission.check_scenario_rollouts`); :func:`iter_archive_members` reads one back
in a single pass to its gzip trailer, for ``niva validate-submission``.
"""

from __future__ import annotations

import gzip
import os
import re
import tarfile
import tempfile
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from niva.atomic import AtomicFile
from niva.grouping import group_by_budget
from niva.wosac.submission import (
    SubmissionError,
    check_scenario_rollouts,
    parse_scenario_rollouts,
    raise_first_error,
    submission_pb2,
)
from niva.wosac.submission_metadata import SubmissionMetadata

SHARD_STEM = "submission.binproto"
# The server's pattern for shard names, as the official tutorial states it.
SERVER_SHARD_NAME = re.compile(r"^.*\.binproto(-\d{5}-of-\d{5})?$")
SHARD_NAME = re.compile(r"^(?P<stem>.*\.binproto)-(?P<index>\d{5})-of-(?P<total>\d{5})$")
PROTOBUF_LIMIT_BYTES = 2**31 - 1  # a serialized message above 2 GiB cannot be parsed (the tutorial's reason to shard)
DEFAULT_MAX_SHARD_BYTES = 512 * 2**20  # well under the protobuf limit, and small enough to parse in little memory


def shard_name(index: int, total: int, stem: str = SHARD_STEM) -> str:
    return f"{stem}-{index:05d}-of-{total:05d}"


def plan_shards(sizes: Sequence[int], max_shard_bytes: int) -> list[list[int]]:
    """Consecutive groups of item indices whose summed sizes stay under ``max_shard_bytes`` (at least one item each)."""
    return group_by_budget((size + 10 for size in sizes), max_shard_bytes)  # + field tag and length varint


def _varint(value: int) -> bytes:
    out = bytearray()
    while True:
        byte = value & 0x7F
        value >>= 7
        if value:
            out.append(byte | 0x80)
        else:
            out.append(byte)
            return bytes(out)


def _scenario_rollouts_field(payload: bytes) -> bytes:
    """``payload`` as field 1 (``scenario_rollouts``, length-delimited) of ``SimAgentsChallengeSubmission``.

    Concatenating serialized fields is the protobuf wire format's own merge, so a shard is written without parsing
    and re-serializing every scenario (gigabytes on the real test set).
    """
    return b"\x0a" + _varint(len(payload)) + payload


@dataclass(frozen=True)
class PackageSummary:
    archive: Path
    num_scenarios: int
    num_shards: int
    uncompressed_bytes: int
    archive_bytes: int


def _checked_scenario_id(path: Path, payload: bytes) -> str:
    """The scenario id of one rollout file, refused (:class:`SubmissionError`) on any defect the validator reports.

    The same :func:`check_scenario_rollouts` as ``niva validate-submission`` (minus the sim-agent ids, which need the
    data), so nothing it would reject (NaN, wrong counts, duplicates) can be packaged.
    """
    proto = parse_scenario_rollouts(path, payload)
    raise_first_error(check_scenario_rollouts(proto, None, f"rollout file {path}"), proto.scenario_id or path.stem,
                      prefix=f"{path}: ")
    return proto.scenario_id


def package_submission(rollout_files: Iterable[str | os.PathLike], archive: str | os.PathLike,
                       metadata: SubmissionMetadata, *, max_shard_bytes: int = DEFAULT_MAX_SHARD_BYTES,
                       progress: bool = True) -> PackageSummary:
    """Pack per-scenario ``ScenarioRollouts`` files into a leaderboard tar.gz, atomically.

    Shards hold consecutive scenarios up to ``max_shard_bytes`` each, are named ``submission.binproto-NNNNN-of-
    NNNNN`` at the archive root and each carries the full metadata (the server reads it per shard). Each shard
    is written to a temporary file beside the archive, streamed into the tar and deleted, so memory stays at one
    shard and disk at the archive plus one shard; the archive itself is an :class:`niva.atomic.AtomicFile`.
    """
    from niva.progress import progress_bar

    files = [Path(p) for p in rollout_files]
    if not files:
        raise SubmissionError("<none>", "no rollout files to package (run `niva rollout` first)")
    if max_shard_bytes >= PROTOBUF_LIMIT_BYTES:
        raise ValueError(f"max_shard_bytes {max_shard_bytes} is not under the protobuf limit {PROTOBUF_LIMIT_BYTES}")
    sizes = [p.stat().st_size for p in files]
    plan = plan_shards(sizes, max_shard_bytes)
    pb = submission_pb2()
    header = pb.SimAgentsChallengeSubmission(
        submission_type=pb.SimAgentsChallengeSubmission.SIM_AGENTS_SUBMISSION, **metadata.to_proto_fields()
    ).SerializeToString()
    archive = Path(archive)
    seen: dict[str, Path] = {}
    uncompressed = 0
    bar = progress_bar(total=len(files), desc="package", unit="scenario", disable=not progress)
    try:
        with AtomicFile(archive) as sink, tarfile.open(fileobj=sink.file, mode="w:gz", compresslevel=6) as tar:
            for index, members in enumerate(plan):
                name = shard_name(index, len(plan))
                with tempfile.NamedTemporaryFile(dir=archive.parent, prefix=f".{name}.", delete=True) as shard:
                    shard.write(header)
                    for i in members:
                        payload = files[i].read_bytes()
                        sid = _checked_scenario_id(files[i], payload)
                        if sid in seen:
                            raise SubmissionError(sid, f"present twice: {seen[sid]} and {files[i]}")
                        seen[sid] = files[i]
                        shard.write(_scenario_rollouts_field(payload))
                        bar.update(1)
                    shard.flush()
                    size = shard.tell()
                    if size >= PROTOBUF_LIMIT_BYTES:
                        raise SubmissionError(sid, f"shard {name} would be {size} bytes, over the protobuf limit")
                    uncompressed += size
                    info = tar.gettarinfo(shard.name, arcname=name)
                    info.mode, info.uid, info.gid, info.uname, info.gname = 0o644, 0, 0, "", ""
                    shard.seek(0)
                    tar.addfile(info, shard)
    finally:
        bar.close()
    return PackageSummary(archive, len(files), len(plan), uncompressed, archive.stat().st_size)


def iter_archive_members(archive: str | os.PathLike) -> Iterator[tuple[tarfile.TarInfo, Any]]:
    """Yield (member, file object or None) for every member of a tar.gz, then verify the gzip trailer.

    One decompression pass. ``tarfile`` stops at the tar end marker and never reads the gzip trailer, so an archive
    cut in its last bytes or with a wrong CRC-32 / length would pass; draining the gzip stream to its end makes
    ``gzip`` check both (raising ``EOFError`` when cut, ``gzip.BadGzipFile`` when corrupt), as ``gzip -t`` does.
    A member's file object is readable only until the next member is yielded (a streamed tar).
    """
    with open(archive, "rb") as raw, gzip.GzipFile(fileobj=raw, mode="rb") as gz:
        with tarfile.open(fileobj=gz, mode="r|") as tar:
            for member in tar:
                yield member, tar.extractfile(member) if member.isfile() else None
        while gz.read(1 << 20):
            pass


def iter_archive_shards(archive: str | os.PathLike) -> Iterator[tuple[tarfile.TarInfo, bytes]]:
    """Yield (member, bytes) for every regular file of a submission archive, one at a time (trailer verified)."""
    for member, f in iter_archive_members(archive):
        if f is not None:
            yield member, f.read()


def parse_shard(data: bytes):
    """One shard's bytes -> ``SimAgentsChallengeSubmission`` (raises ``DecodeError`` when it is not one)."""
    proto = submission_pb2().SimAgentsChallengeSubmission()
    proto.ParseFromString(data)
    return proto


def human_bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if abs(n) < 1024 or unit == "TiB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1024
    return f"{n} B"
