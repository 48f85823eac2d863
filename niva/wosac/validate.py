"""``niva validate-submission``: the full pre-upload check of a WOSAC archive, every problem with its fix.

The server answers most defects with a bare "Invalid submission". This re-reads the archive exactly as uploaded
and reports all of them at once: a non-gzip, truncated or corrupt archive (to the end of the gzip stream, its CRC
and length checked), files that are not shards, shard names off the server's pattern or badly numbered, shards that
are not ``SimAgentsChallengeSubmission``, missing/placeholder/inconsistent metadata, scenarios missing, extra or
present twice, wrong joint-scene counts, missing sim agents or extra objects, wrong step counts, non-finite values,
and the sizes. The official ``submission_specs.validate_scenario_rollouts`` runs last on every scenario our checks
passed, so the report is never more lenient than the package (which runs the same per-scenario checks).
"""

from __future__ import annotations

import gzip
import os
import tarfile
import zlib
from collections import Counter, defaultdict
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from niva.wosac.submission import SUBMISSION_ROLLOUTS, Problem, check_scenario_rollouts
from niva.wosac.submission_archive import (
    PROTOBUF_LIMIT_BYTES,
    SERVER_SHARD_NAME,
    SHARD_NAME,
    human_bytes,
    iter_archive_members,
    parse_shard,
)
from niva.wosac.submission_metadata import metadata_from_proto, metadata_problems

_GZIP_MAGIC = b"\x1f\x8b"
REPACKAGE = "re-run `niva package --rollouts DIR --out ARCHIVE --metadata configs/submission.yaml`"


@dataclass
class ValidationReport:
    archive: Path
    problems: list[Problem] = field(default_factory=list)
    num_shards: int = 0
    num_scenarios: int = 0
    archive_bytes: int = 0
    uncompressed_bytes: int = 0
    largest_shard_bytes: int = 0
    num_expected_scenarios: int | None = None

    @property
    def errors(self) -> list[Problem]:
        return [p for p in self.problems if p.severity == "error"]

    @property
    def warnings(self) -> list[Problem]:
        return [p for p in self.problems if p.severity != "error"]

    @property
    def ok(self) -> bool:
        return not self.errors

    def kinds(self) -> Counter:
        return Counter(p.kind for p in self.problems)

    def format(self, max_per_kind: int = 10) -> str:
        lines = [f"submission archive {self.archive}"]
        lines.append(
            f"  {self.num_shards} shard(s), {self.num_scenarios} scenario(s)"
            + (f" of {self.num_expected_scenarios} in the data" if self.num_expected_scenarios is not None else "")
            + f"; archive {human_bytes(self.archive_bytes)}, uncompressed {human_bytes(self.uncompressed_bytes)}, "
            f"largest shard {human_bytes(self.largest_shard_bytes)}"
        )
        shown: Counter = Counter()
        for p in self.errors + self.warnings:
            shown[p.kind] += 1
            if shown[p.kind] <= max_per_kind:
                lines.append(f"  {p}")
        for kind, count in self.kinds().items():
            if count > max_per_kind:
                lines.append(f"  ... and {count - max_per_kind} more {kind} problem(s)")
        lines.append(f"  RESULT: {'OK' if self.ok else 'INVALID'} ({len(self.errors)} error(s), "
                     f"{len(self.warnings)} warning(s))")
        return "\n".join(lines)


def _expected_sim_agents(data: str | os.PathLike | Iterable[str | os.PathLike], progress: bool,
                         max_scenarios: int | None = None):
    """scenario_id -> (sim agent ids, a skeleton Scenario for the official check: ids + validity only)."""
    from waymo_open_dataset.protos import scenario_pb2

    from niva.data.scenario import CURRENT_TIME_INDEX
    from niva.data.womd import read_scenarios
    from niva.progress import progress_bar
    from niva.wosac.submission import sim_agent_ids

    out: dict[str, tuple[list[int], Any]] = {}
    dupes: list[str] = []
    for sc in progress_bar(read_scenarios(data), desc="read test data", unit="scenario", disable=not progress):
        if max_scenarios is not None and len(out) >= max_scenarios:
            break
        skeleton = scenario_pb2.Scenario(scenario_id=sc.scenario_id, sdc_track_index=sc.sdc_track_index)
        for track in sc.tracks:
            t = skeleton.tracks.add(id=track.id)
            for s in track.states[: CURRENT_TIME_INDEX + 1]:
                t.states.add(valid=s.valid)
        if sc.scenario_id in out:
            dupes.append(sc.scenario_id)
        out[sc.scenario_id] = (sim_agent_ids(sc), skeleton)
    return out, dupes


def validate_archive(archive: str | os.PathLike, data: str | os.PathLike | Iterable | None = None, *,
                     allow_placeholders: bool = False, max_scenarios: int | None = None,
                     progress: bool = True) -> ValidationReport:
    """Check one archive (and, with ``data`` = the test split's shards, its coverage and every object).

    ``max_scenarios``: expect only the first N scenarios of ``data`` (a partial dry run, never an upload).
    """
    from google.protobuf.message import DecodeError
    from waymo_open_dataset.utils.sim_agents import submission_specs

    from niva.progress import progress_bar

    archive = Path(archive)
    report = ValidationReport(archive=archive)
    add = report.problems.append
    if not archive.is_file():
        add(Problem("archive_missing", str(archive), "no such file", REPACKAGE))
        return report
    report.archive_bytes = archive.stat().st_size
    with open(archive, "rb") as f:
        magic = f.read(2)
    if magic != _GZIP_MAGIC:
        add(Problem("not_gzip", str(archive), f"not a gzip file (starts with {magic!r})",
                    "the server takes a .tar.gz: " + REPACKAGE + " (do not upload a bare .tar or .binproto)"))
        return report

    expected: dict[str, tuple[list[int], Any]] | None = None
    if data is not None:
        expected, dupes = _expected_sim_agents(data, progress, max_scenarios)
        report.num_expected_scenarios = len(expected)
        for sid in dupes:
            add(Problem("data_duplicate", f"data scenario {sid}", "the data holds this scenario twice",
                        "check --data: the same shard matched twice?", "warning"))

    seen: dict[str, str] = {}
    shard_names: list[str] = []
    first_meta: dict[str, Any] | None = None
    first_shard = ""
    bar = progress_bar(desc="validate", unit="scenario", total=report.num_expected_scenarios, disable=not progress)
    try:
        for member, fobj in iter_archive_members(archive):
            where = f"shard {member.name}"
            if member.isdir():
                continue
            if not member.isfile():
                add(Problem("shard_not_file", where, "archive member is a link or device, not a file",
                            REPACKAGE))
                continue
            base = os.path.basename(member.name)
            if not SERVER_SHARD_NAME.match(base):
                # Not a shard at all (a README, a stray file): one problem, not also a parse error or a count.
                add(Problem("shard_name", where, "not a shard: the server reads only *.binproto-NNNNN-of-NNNNN "
                            "files", "remove it from the archive (or " + REPACKAGE + ")"))
                continue
            if "/" in member.name.strip("./") or not SHARD_NAME.match(base):
                add(Problem("shard_name", where,
                            "name must be at the archive root and match *.binproto-NNNNN-of-NNNNN",
                            "rename to submission.binproto-00000-of-000NN (or " + REPACKAGE + ")"))
            shard_names.append(base)
            report.num_shards += 1
            report.uncompressed_bytes += member.size
            report.largest_shard_bytes = max(report.largest_shard_bytes, member.size)
            if member.size >= PROTOBUF_LIMIT_BYTES:
                add(Problem("shard_too_large", where, f"{human_bytes(member.size)}, over the 2 GiB protobuf limit",
                            "re-package with smaller shards (`niva package --max-shard-mb 512`)"))
                continue
            payload = fobj.read() if fobj is not None else b""
            try:
                shard = parse_shard(payload)
            except DecodeError as exc:
                add(Problem("shard_parse", where, f"not a SimAgentsChallengeSubmission ({exc})", REPACKAGE))
                continue
            if shard.submission_type != shard.SIM_AGENTS_SUBMISSION:
                add(Problem("submission_type", where, "submission_type is not SIM_AGENTS_SUBMISSION", REPACKAGE))
            meta = metadata_from_proto(shard)
            if first_meta is None:
                first_meta, first_shard = meta, base
                report.problems.extend(metadata_problems(meta, where, allow_placeholders))
            else:
                differ = sorted(k for k in meta if meta[k] != first_meta[k])
                if differ:
                    add(Problem("metadata_inconsistent", where, f"metadata {differ} differ from {first_shard}",
                                "every shard must carry the same metadata: " + REPACKAGE))
            for sr in shard.scenario_rollouts:
                sid = sr.scenario_id
                report.num_scenarios += 1
                bar.update(1)
                if sid in seen:
                    add(Problem("scenario_duplicate", f"{where} scenario {sid}", f"also in shard {seen[sid]}",
                                "each scenario must appear once: remove the duplicate rollout file, "
                                + REPACKAGE))
                    continue
                seen[sid] = base
                ids = None
                if expected is not None:
                    if sid not in expected:
                        add(Problem("scenario_unknown", f"{where} scenario {sid}",
                                    "not a scenario of the given test data",
                                    "rollouts from another split or data set? delete them and re-package"))
                        continue
                    ids = expected[sid][0]
                found = check_scenario_rollouts(sr, ids, where, SUBMISSION_ROLLOUTS)
                report.problems.extend(found)
                if not found and expected is not None:
                    try:
                        submission_specs.validate_scenario_rollouts(sr, expected[sid][1])
                    except ValueError as exc:
                        add(Problem("official_check", f"{where} scenario {sid}", str(exc),
                                    "re-run `niva rollout` for this scenario and re-package"))
    except PermissionError:
        raise  # cannot be read at all: the CLI's one-line error, not a defect of the archive
    except (EOFError, tarfile.ReadError, gzip.BadGzipFile, zlib.error, OSError) as exc:
        add(_damage_problem(archive, exc))
    finally:
        bar.close()

    if report.num_shards == 0 and not report.errors:
        add(Problem("no_shards", str(archive), "the archive holds no shard files", REPACKAGE))
    _check_numbering(shard_names, report)
    if expected is not None:
        missing = sorted(set(expected) - set(seen))
        for sid in missing:
            add(Problem("scenario_missing", f"scenario {sid}", "in the test data but not in the archive",
                        "roll it out (`niva rollout` resumes and fills the gap), then " + REPACKAGE))
    else:
        add(Problem("no_data", str(archive), "no --data given: coverage and object ids were not checked",
                    "pass --data TEST_GLOB (the testing split's shards)", "warning"))
    return report


def _damage_problem(archive: Path, exc: BaseException) -> Problem:
    """A gzip/tar stream that breaks off (``archive_truncated``) or fails its checks (``archive_corrupt``)."""
    if isinstance(exc, EOFError) or "unexpected end of data" in str(exc):
        return Problem("archive_truncated", str(archive),
                       f"the archive ends before its gzip end marker and trailer ({exc})",
                       "the file is cut short (an interrupted download, copy or `niva package`; `gzip -t` "
                       "reports it too): copy it again or " + REPACKAGE)
    if isinstance(exc, tarfile.ReadError):  # the gzip layer was fine so far: what it holds is no (intact) tar
        return Problem("archive_corrupt", str(archive), f"the gzip data is not a readable tar ({exc})",
                       "copy it again or " + REPACKAGE + " (the server takes a tar.gz of shards, not a gzipped "
                       ".binproto)")
    return Problem("archive_corrupt", str(archive), f"the compressed data is corrupt ({exc})",
                   "the file was damaged after packaging (a bad copy or disk; `gzip -t` reports it too): "
                   "copy it again or " + REPACKAGE)


def _check_numbering(names: list[str], report: ValidationReport) -> None:
    groups: dict[str, list[tuple[int, int, str]]] = defaultdict(list)
    for name in names:
        m = SHARD_NAME.match(name)
        if m:
            groups[m["stem"]].append((int(m["index"]), int(m["total"]), name))
    for stem, items in groups.items():
        totals = {total for _, total, _ in items}
        if len(totals) > 1:
            report.problems.append(Problem("shard_numbering", stem,
                                           f"shards disagree on the shard count {sorted(totals)}", REPACKAGE))
            continue
        total = totals.pop()
        indices = Counter(i for i, _, _ in items)
        missing = sorted(set(range(total)) - set(indices))
        extra = sorted(i for i in indices if i >= total)
        twice = sorted(i for i, c in indices.items() if c > 1)
        if missing or extra or twice:
            report.problems.append(Problem(
                "shard_numbering", stem,
                f"of {total} shards: missing {missing[:10]}, out of range {extra[:10]}, repeated {twice[:10]}",
                "shards must be numbered 00000..N-1 of N: " + REPACKAGE))
