"""The one place that knows the WOSAC submission format.

``Rollouts`` (numpy) <-> ``sim_agents_submission_pb2.ScenarioRollouts`` (one file per scenario), the submission
metadata (``configs/submission.yaml`` -> the ``SimAgentsChallengeSubmission`` fields of waymo-open-dataset 1.6.7),
and the archive the leaderboard accepts: a tar.gz of ``submission.binproto-NNNNN-of-NNNNN`` shards, each a
``SimAgentsChallengeSubmission`` carrying the metadata and a share of the scenarios.

Why our own checks before the official ``submission_specs.validate_scenario_rollouts``: the official one stops at
the first problem with a message that names neither the scenario nor, for non-finite values, anything at all (it
does not check them). We say which scenario, object, rollout and step is wrong, then still run the official check,
so nothing it rejects can be written. Only protobuf is imported here (no TensorFlow).
"""

from __future__ import annotations

import dataclasses
import gzip
import math
import os
import re
import tarfile
import tempfile
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from niva.sim.rollouts import NUM_FUTURE_STEPS, Rollouts
from niva.atomic import atomic_write_bytes
from niva.grouping import group_by_budget
from niva.errors import NivaError

SUBMISSION_ROLLOUTS = 32  # JointScenes per scenario the server requires
SUBMISSION_STEPS = NUM_FUTURE_STEPS
CURRENT_TIME_INDEX = 10
TRAJECTORY_FIELDS = ("center_x", "center_y", "center_z", "heading")
ROLLOUT_SUFFIX = ".binproto"  # OUT/rollouts/<scenario_id>.binproto
SHARD_STEM = "submission.binproto"
# The server's pattern for shard names, as the official tutorial states it.
SERVER_SHARD_NAME = re.compile(r"^.*\.binproto(-\d{5}-of-\d{5})?$")
SHARD_NAME = re.compile(r"^(?P<stem>.*\.binproto)-(?P<index>\d{5})-of-(?P<total>\d{5})$")
PROTOBUF_LIMIT_BYTES = 2**31 - 1  # a serialized message above 2 GiB cannot be parsed (the tutorial's reason to shard)
DEFAULT_MAX_SHARD_BYTES = 512 * 2**20  # well under the protobuf limit, and small enough to parse in little memory
PLACEHOLDER_MARK = "CHANGE-ME"  # configs/submission.yaml ships with these; the validator refuses them for upload
DEFAULT_METADATA = "configs/submission.yaml"  # relative to the cwd, else to the repository (see metadata_path)


class SubmissionError(ValueError, NivaError):
    """Rollouts that would make an invalid submission. Names the scenario (and object) so it can be fixed."""

    def __init__(self, scenario_id: str, message: str, object_id: int | None = None):
        self.scenario_id = scenario_id
        self.object_id = object_id
        where = f"scenario {scenario_id}" + (f", object {object_id}" if object_id is not None else "")
        super().__init__(f"{where}: {message}")


class MetadataError(ValueError, NivaError):
    """The submission metadata file is missing, unreadable or lacks required fields."""


@dataclass(frozen=True)
class Problem:
    """One defect of a submission, with what to do about it (what the server would only call "Invalid")."""

    kind: str
    where: str
    message: str
    fix: str
    severity: str = "error"  # "error" | "warning"
    object_id: int | None = None  # the object it concerns, so `niva package` can name it in a SubmissionError

    def __str__(self) -> str:
        return f"[{self.severity}] {self.kind}: {self.where}: {self.message} -> {self.fix}"


# ----------------------------------------------------------------------------------------------- sim agents


def _pb():
    from waymo_open_dataset.protos import sim_agents_submission_pb2

    return sim_agents_submission_pb2


def _specs():
    from waymo_open_dataset.utils.sim_agents import submission_specs

    return submission_specs


def sim_agent_ids(scenario) -> list[int]:
    """The objects the challenge requires simulated (valid at step 10), as the official package lists them."""
    specs = _specs()
    return list(specs.get_sim_agent_ids(scenario, specs.ChallengeType.SIM_AGENTS))


# --------------------------------------------------------------------------------- Rollouts -> ScenarioRollouts


def check_rollouts(rollouts: Rollouts, expected_ids: Sequence[int], num_rollouts: int = SUBMISSION_ROLLOUTS) -> None:
    """Raise :class:`SubmissionError` naming the first defect: counts, object ids, non-finite values."""
    sid = rollouts.scenario_id
    if not sid:
        raise SubmissionError("<empty>", "the scenario id is empty")
    if rollouts.num_rollouts != num_rollouts:
        raise SubmissionError(
            sid, f"{rollouts.num_rollouts} rollouts, expected {num_rollouts} (the challenge needs exactly 32)"
        )
    if rollouts.num_steps != SUBMISSION_STEPS:
        raise SubmissionError(sid, f"{rollouts.num_steps} future steps per trajectory, expected {SUBMISSION_STEPS}")
    ids = [int(i) for i in rollouts.object_id]
    for oid in ids:
        if not -(2**31) <= oid < 2**31:
            raise SubmissionError(sid, "object id does not fit the proto's int32 object_id", oid)
    seen: set[int] = set()
    for oid in ids:
        if oid in seen:
            raise SubmissionError(sid, "object id appears twice in the rollouts", oid)
        seen.add(oid)
    expected = [int(i) for i in expected_ids]
    missing = [i for i in expected if i not in seen]
    if missing:
        raise SubmissionError(
            sid, f"sim agent missing from the rollouts ({len(missing)} missing in all: {missing[:10]})", missing[0]
        )
    expected_set = set(expected)
    extra = [i for i in ids if i not in expected_set]
    if extra:
        raise SubmissionError(
            sid, f"object is not a sim agent (not valid at step {CURRENT_TIME_INDEX}; {len(extra)} such)", extra[0]
        )
    finite = np.isfinite(rollouts.trajectory)
    if not finite.all():
        r, n, t, f = (int(v) for v in np.argwhere(~finite)[0])
        count = int((~finite).sum())
        raise SubmissionError(
            sid,
            f"non-finite {TRAJECTORY_FIELDS[f]} = {rollouts.trajectory[r, n, t, f]} at rollout {r}, future step {t} "
            f"({count} non-finite values in the scenario)",
            ids[n],
        )


def to_scenario_rollouts(rollouts: Rollouts, scenario, num_rollouts: int = SUBMISSION_ROLLOUTS):
    """``Rollouts`` -> validated ``ScenarioRollouts`` (raises :class:`SubmissionError`, builds nothing invalid).

    ``scenario`` is the ``scenario_pb2.Scenario`` the rollouts start from (history is enough: only validity at step
    10 decides the sim agents). ``num_rollouts`` other than 32 is for local evaluation only; such files are
    checked scene by scene with the official ``validate_joint_scene`` and can never be packaged.
    """
    if rollouts.scenario_id != scenario.scenario_id:
        raise SubmissionError(
            rollouts.scenario_id, f"rollouts are for scenario {rollouts.scenario_id}, data is {scenario.scenario_id}"
        )
    check_rollouts(rollouts, sim_agent_ids(scenario), num_rollouts)
    pb = _pb()
    proto = pb.ScenarioRollouts(scenario_id=rollouts.scenario_id)
    ids = rollouts.object_id.tolist()
    for r in range(rollouts.num_rollouts):
        scene = proto.joint_scenes.add()
        traj = rollouts.trajectory[r]
        for n, oid in enumerate(ids):
            st = scene.simulated_trajectories.add()
            st.object_id = oid
            st.center_x.extend(traj[n, :, 0].tolist())
            st.center_y.extend(traj[n, :, 1].tolist())
            st.center_z.extend(traj[n, :, 2].tolist())
            st.heading.extend(traj[n, :, 3].tolist())
    specs = _specs()
    try:
        if num_rollouts == SUBMISSION_ROLLOUTS:
            specs.validate_scenario_rollouts(proto, scenario, specs.ChallengeType.SIM_AGENTS)
        else:
            for scene in proto.joint_scenes:
                specs.validate_joint_scene(scene, scenario, specs.ChallengeType.SIM_AGENTS)
    except ValueError as exc:  # our checks should have caught it first; never write what the official one rejects
        raise SubmissionError(rollouts.scenario_id, f"official validation failed: {exc}") from exc
    return proto


def from_scenario_rollouts(proto) -> Rollouts:
    """``ScenarioRollouts`` -> ``Rollouts`` (objects in the first joint scene's order; every scene must agree)."""
    sid = proto.scenario_id
    if not proto.joint_scenes:
        raise SubmissionError(sid, "no joint scenes")
    first = [t.object_id for t in proto.joint_scenes[0].simulated_trajectories]
    order = {oid: i for i, oid in enumerate(first)}
    steps = len(proto.joint_scenes[0].simulated_trajectories[0].center_x) if first else 0
    out = np.empty((len(proto.joint_scenes), len(first), steps, 4), dtype=np.float32)
    for r, scene in enumerate(proto.joint_scenes):
        ids = [t.object_id for t in scene.simulated_trajectories]
        if sorted(ids) != sorted(first):
            raise SubmissionError(sid, f"joint scene {r} simulates other objects than joint scene 0")
        for st in scene.simulated_trajectories:
            n = order[st.object_id]
            for f, name in enumerate(TRAJECTORY_FIELDS):
                values = getattr(st, name)
                if len(values) != steps:
                    raise SubmissionError(sid, f"joint scene {r}: {len(values)} {name} values, expected {steps}",
                                          st.object_id)
                out[r, n, :, f] = values
    return Rollouts(scenario_id=sid, object_id=np.asarray(first, dtype=np.int64), trajectory=out)


# ------------------------------------------------------------------------------------- files (atomic writes)


def rollout_path(rollouts_dir: str | os.PathLike, scenario_id: str) -> Path:
    return Path(rollouts_dir) / f"{scenario_id}{ROLLOUT_SUFFIX}"


def write_scenario_rollouts(path: str | os.PathLike, proto) -> Path:
    """Write one serialized ``ScenarioRollouts`` atomically (temp file + rename: a crash leaves no partial file)."""
    path = Path(path)
    atomic_write_bytes(path, proto.SerializeToString())
    return path


def export_rollouts(rollouts: Rollouts, scenario, rollouts_dir: str | os.PathLike,
                    num_rollouts: int = SUBMISSION_ROLLOUTS) -> Path:
    """Validate and write ``OUT/rollouts/<scenario_id>.binproto``; nothing is written if validation fails."""
    proto = to_scenario_rollouts(rollouts, scenario, num_rollouts)
    return write_scenario_rollouts(rollout_path(rollouts_dir, rollouts.scenario_id), proto)


def read_scenario_rollouts(path: str | os.PathLike):
    """Parse one ``ScenarioRollouts`` file; a clear error names the file if it does not parse."""
    from google.protobuf.message import DecodeError

    path = Path(path)
    proto = _pb().ScenarioRollouts()
    try:
        proto.ParseFromString(path.read_bytes())
    except DecodeError as exc:
        raise SubmissionError(path.stem, f"{path} is not a ScenarioRollouts protobuf ({exc})") from exc
    if not proto.scenario_id:
        raise SubmissionError(path.stem, f"{path} has no scenario_id")
    return proto


def list_rollout_files(rollouts_dir: str | os.PathLike) -> list[Path]:
    """The per-scenario rollout files of a directory, sorted by name (sidecars starting with ``_`` or ``.`` skipped)."""
    root = Path(rollouts_dir)
    return sorted(p for p in root.glob(f"*{ROLLOUT_SUFFIX}") if not p.name.startswith(("_", ".")))


# ------------------------------------------------------------------------------------------- proto-level checks


def check_scenario_rollouts(proto, expected_ids: Sequence[int] | None, where: str,
                            num_rollouts: int = SUBMISSION_ROLLOUTS) -> list[Problem]:
    """Every defect of one ``ScenarioRollouts`` read back from disk or an archive, summarised per kind."""
    sid = proto.scenario_id or "<no scenario_id>"
    loc = f"{where} scenario {sid}"
    problems: list[Problem] = []
    if not proto.scenario_id:
        problems.append(Problem("scenario_id", where, "a ScenarioRollouts has no scenario_id",
                                "re-export the rollouts with `niva rollout` (it always sets the id)"))
    if len(proto.joint_scenes) != num_rollouts:
        problems.append(Problem("rollout_count", loc, f"{len(proto.joint_scenes)} joint scenes, expected {num_rollouts}",
                                f"re-run `niva rollout --rollouts {num_rollouts}` for this scenario (delete its file)"))
    expected = set(int(i) for i in expected_ids) if expected_ids is not None else None
    missing: dict[int, int] = {}
    extra: dict[int, int] = {}
    dupes: dict[int, int] = {}
    bad_len: dict[tuple[int, str, int], int] = {}
    nonfinite: dict[int, tuple[int, str, int]] = {}
    for r, scene in enumerate(proto.joint_scenes):
        ids = []
        for st in scene.simulated_trajectories:
            ids.append(st.object_id)
            for name in TRAJECTORY_FIELDS:
                values = getattr(st, name)
                if len(values) != SUBMISSION_STEPS:
                    bad_len[(st.object_id, name, len(values))] = bad_len.get((st.object_id, name, len(values)), 0) + 1
                elif st.object_id not in nonfinite and not math.isfinite(sum(values)):
                    # A sum of float32 values cannot overflow a Python float, so only NaN/inf make it non-finite
                    # (3x cheaper than an array per field; this runs on every trajectory of the test set, twice).
                    bad = np.flatnonzero(~np.isfinite(np.asarray(values, dtype=np.float64)))
                    if bad.size:
                        nonfinite[st.object_id] = (r, name, int(bad[0]))
        seen: set[int] = set()
        for oid in ids:
            if oid in seen:
                dupes[oid] = dupes.get(oid, 0) + 1
            seen.add(oid)
        if expected is not None:
            for oid in expected - seen:
                missing[oid] = missing.get(oid, 0) + 1
            for oid in seen - expected:
                extra[oid] = extra.get(oid, 0) + 1
    fix_rerun = "delete this scenario's rollout file and re-run `niva rollout` (a fixed policy), then re-package"
    for oid, n in sorted(missing.items()):
        problems.append(Problem("missing_sim_agent", f"{loc} object {oid}",
                                f"sim agent (valid at step {CURRENT_TIME_INDEX}) missing from {n} joint scene(s)",
                                fix_rerun + "; every object valid at step 10 must be simulated", object_id=oid))
    for oid, n in sorted(extra.items()):
        problems.append(Problem("extra_object", f"{loc} object {oid}",
                                f"object is not a sim agent of this scenario (in {n} joint scene(s))",
                                fix_rerun + "; simulate only objects valid at step 10 (wrong data split?)",
                                object_id=oid))
    for oid, n in sorted(dupes.items()):
        problems.append(Problem("duplicate_object", f"{loc} object {oid}",
                                f"object appears more than once in {n} joint scene(s)", fix_rerun, object_id=oid))
    for (oid, name, length), n in sorted(bad_len.items()):
        problems.append(Problem("step_count", f"{loc} object {oid}",
                                f"{name} has {length} steps in {n} joint scene(s), expected {SUBMISSION_STEPS}",
                                fix_rerun + f"; trajectories cover exactly the {SUBMISSION_STEPS} future steps 11..90",
                                object_id=oid))
    for oid, (r, name, t) in sorted(nonfinite.items()):
        problems.append(Problem("non_finite", f"{loc} object {oid}",
                                f"non-finite {name} (first at joint scene {r}, future step {t})",
                                fix_rerun + "; the policy produced NaN/inf (check its inputs and numerics)",
                                object_id=oid))
    return problems


# ------------------------------------------------------------------------------------------------ metadata


def _metadata_descriptor_fields() -> list[str]:
    fields = _pb().SimAgentsChallengeSubmission.DESCRIPTOR.fields
    return [f.name for f in fields if f.name not in ("scenario_rollouts", "submission_type")]


# Fields the server needs filled in (every metadata field of the 1.6.7 proto except the conditional model names).
REQUIRED_METADATA = (
    "account_name", "unique_method_name", "authors", "affiliation", "description", "method_link",
    "num_model_parameters", "uses_lidar_data", "uses_camera_data", "uses_public_model_pretraining",
    "acknowledge_complies_with_closed_loop_requirement",
)
BOOL_METADATA = ("uses_lidar_data", "uses_camera_data", "uses_public_model_pretraining",
                 "acknowledge_complies_with_closed_loop_requirement")
LIST_METADATA = ("authors", "public_model_names")


@dataclass(frozen=True)
class SubmissionMetadata:
    """The ``SimAgentsChallengeSubmission`` metadata fields (waymo-open-dataset 1.6.7), one per proto field."""

    account_name: str
    unique_method_name: str
    authors: tuple[str, ...]
    affiliation: str
    description: str
    method_link: str
    num_model_parameters: str
    uses_lidar_data: bool
    uses_camera_data: bool
    uses_public_model_pretraining: bool
    acknowledge_complies_with_closed_loop_requirement: bool
    public_model_names: tuple[str, ...] = ()

    def to_proto_fields(self) -> dict[str, Any]:
        values = dataclasses.asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in values.items()}


def metadata_problems(values: dict[str, Any], where: str, allow_placeholders: bool = False) -> list[Problem]:
    """Missing, empty, mistyped or placeholder metadata fields (of a config file or of a parsed shard)."""
    problems: list[Problem] = []
    placeholders: list[str] = []
    fix = "set it in the metadata file (configs/submission.yaml) and re-run `niva package`"
    for name in REQUIRED_METADATA:
        value = values.get(name)
        if name in BOOL_METADATA:
            if not isinstance(value, bool):
                problems.append(Problem("metadata_missing", where, f"{name} is missing or not true/false", fix))
            continue
        if value is None or (isinstance(value, str) and not value.strip()) or (
                isinstance(value, (list, tuple)) and not [v for v in value if str(v).strip()]):
            problems.append(Problem("metadata_missing", where, f"required field {name} is empty", fix))
            continue
        items = value if isinstance(value, (list, tuple)) else [value]
        if any(PLACEHOLDER_MARK in str(v) for v in items):
            placeholders.append(name)
    if placeholders:
        problems.append(Problem("metadata_placeholder", where,
                                f"{', '.join(placeholders)} still hold the shipped {PLACEHOLDER_MARK} placeholders",
                                "fill them in a copy of configs/submission.yaml, pass it as --metadata, re-package",
                                "warning" if allow_placeholders else "error"))
    if values.get("acknowledge_complies_with_closed_loop_requirement") is False:
        problems.append(Problem("metadata_closed_loop", where,
                                "acknowledge_complies_with_closed_loop_requirement is false",
                                "the server rejects such submissions: only a policy that simulates closed-loop "
                                "(no logged future, no shared intentions with the AV) may set it true"))
    if values.get("uses_public_model_pretraining") is True and not values.get("public_model_names"):
        problems.append(Problem("metadata_missing", where,
                                "uses_public_model_pretraining is true but public_model_names is empty", fix))
    nparams = values.get("num_model_parameters")
    if isinstance(nparams, str) and nparams.strip() and PLACEHOLDER_MARK not in nparams:
        try:
            float(nparams.replace(",", "").rstrip("KkMmBb"))
        except ValueError:
            problems.append(Problem("metadata_invalid", where, f"num_model_parameters {nparams!r} is not a number",
                                    "give the parameter count, e.g. 3200000 or 3.2M"))
    return problems


def metadata_path(path: str | os.PathLike | None = None) -> Path:
    """``--metadata`` as given, or the default: ``configs/submission.yaml`` of the cwd, else of this repository.

    The default is relative, so ``niva package`` run outside the repository root would not find the shipped file;
    when neither exists the error says where it looked.
    """
    if path is not None:
        return Path(path)
    here = Path(DEFAULT_METADATA)
    if here.is_file():
        return here
    import niva

    repo = Path(niva.__file__).resolve().parents[1] / DEFAULT_METADATA
    if repo.is_file():
        return repo
    raise MetadataError(f"no metadata file: neither {here.resolve()} nor {repo} exists; pass --metadata FILE "
                        f"(a filled-in copy of the repository's {DEFAULT_METADATA})")


def load_metadata(path: str | os.PathLike, *, num_model_parameters: int | None = None, policy: str = "",
                  allow_placeholders: bool = False) -> SubmissionMetadata:
    """Read ``configs/submission.yaml`` (or ``.json``) into :class:`SubmissionMetadata`.

    ``num_model_parameters: auto`` takes the policy's own count; ``{policy}`` in any string is the policy name.
    Raises :class:`MetadataError` listing every missing or invalid field.
    """
    import json

    import yaml

    path = Path(path)
    try:
        text = path.read_text()
        raw = json.loads(text) if path.suffix == ".json" else yaml.safe_load(text)
    except (OSError, ValueError, yaml.YAMLError) as exc:
        raise MetadataError(f"metadata file {path}: {exc}") from exc
    if not isinstance(raw, dict):
        raise MetadataError(f"metadata file {path}: expected a mapping of field: value")
    known = set(_metadata_descriptor_fields())
    unknown = sorted(set(raw) - known)
    if unknown:
        raise MetadataError(f"metadata file {path}: unknown field(s) {unknown}; the 1.6.7 proto has {sorted(known)}")
    values: dict[str, Any] = {}
    for name in known:
        value = raw.get(name)
        if name == "num_model_parameters":
            if value is None or str(value).strip().lower() == "auto":
                value = None if num_model_parameters is None else str(int(num_model_parameters))
            else:
                value = str(value)
        elif name in LIST_METADATA:
            value = [] if value is None else [value] if isinstance(value, str) else list(value)
            value = [str(v).replace("{policy}", policy) for v in value]
        elif isinstance(value, str):
            value = value.replace("{policy}", policy)
        values[name] = value
    errors = [p for p in metadata_problems(values, str(path), allow_placeholders) if p.severity == "error"]
    if errors:
        raise MetadataError(f"metadata file {path}:\n" + "\n".join(f"  - {p.message} -> {p.fix}" for p in errors))
    return SubmissionMetadata(
        account_name=values["account_name"], unique_method_name=values["unique_method_name"],
        authors=tuple(values["authors"]), affiliation=values["affiliation"], description=values["description"],
        method_link=values["method_link"], num_model_parameters=values["num_model_parameters"],
        uses_lidar_data=values["uses_lidar_data"], uses_camera_data=values["uses_camera_data"],
        uses_public_model_pretraining=values["uses_public_model_pretraining"],
        acknowledge_complies_with_closed_loop_requirement=values["acknowledge_complies_with_closed_loop_requirement"],
        public_model_names=tuple(values["public_model_names"]),
    )


def metadata_from_proto(submission) -> dict[str, Any]:
    """The metadata fields of a parsed ``SimAgentsChallengeSubmission`` (unset scalar fields -> None)."""
    values: dict[str, Any] = {}
    for name in _metadata_descriptor_fields():
        if name in LIST_METADATA:
            values[name] = list(getattr(submission, name))
        else:
            values[name] = getattr(submission, name) if submission.HasField(name) else None
    return values


# ---------------------------------------------------------------------------------------------- packaging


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
    from google.protobuf.message import DecodeError

    proto = _pb().ScenarioRollouts()
    try:
        proto.ParseFromString(payload)
    except DecodeError as exc:
        raise SubmissionError(path.stem, f"{path} is not a ScenarioRollouts protobuf ({exc})") from exc
    errors = [p for p in check_scenario_rollouts(proto, None, f"rollout file {path}") if p.severity == "error"]
    if errors:
        first = errors[0]
        more = f" (and {len(errors) - 1} more problem(s) in this file)" if len(errors) > 1 else ""
        raise SubmissionError(proto.scenario_id or path.stem, f"{path}: {first.message}{more} -> {first.fix}",
                              first.object_id)
    return proto.scenario_id


def package_submission(rollout_files: Iterable[str | os.PathLike], archive: str | os.PathLike,
                       metadata: SubmissionMetadata, *, max_shard_bytes: int = DEFAULT_MAX_SHARD_BYTES,
                       progress: bool = True) -> PackageSummary:
    """Pack per-scenario ``ScenarioRollouts`` files into a leaderboard tar.gz, atomically.

    Shards hold consecutive scenarios up to ``max_shard_bytes`` each, are named ``submission.binproto-NNNNN-of-
    NNNNN`` at the archive root and each carries the full metadata (the server reads it per shard). Each shard
    is written to a temporary file beside the archive, streamed into the tar and deleted, so memory stays at one
    shard and disk at the archive plus one shard.
    """
    from tqdm import tqdm

    files = [Path(p) for p in rollout_files]
    if not files:
        raise SubmissionError("<none>", "no rollout files to package (run `niva rollout` first)")
    if max_shard_bytes >= PROTOBUF_LIMIT_BYTES:
        raise ValueError(f"max_shard_bytes {max_shard_bytes} is not under the protobuf limit {PROTOBUF_LIMIT_BYTES}")
    sizes = [p.stat().st_size for p in files]
    plan = plan_shards(sizes, max_shard_bytes)
    pb = _pb()
    header = pb.SimAgentsChallengeSubmission(
        submission_type=pb.SimAgentsChallengeSubmission.SIM_AGENTS_SUBMISSION, **metadata.to_proto_fields()
    ).SerializeToString()
    archive = Path(archive)
    archive.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_archive = tempfile.mkstemp(prefix=f".{archive.name}.", suffix=".tmp", dir=archive.parent)
    os.close(fd)
    seen: dict[str, Path] = {}
    uncompressed = 0
    bar = tqdm(total=len(files), desc="package", unit="scenario", disable=not progress)
    try:
        with tarfile.open(tmp_archive, mode="w:gz", compresslevel=6) as tar:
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
        os.replace(tmp_archive, archive)
    finally:
        bar.close()
        if os.path.exists(tmp_archive):
            os.unlink(tmp_archive)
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
    proto = _pb().SimAgentsChallengeSubmission()
    proto.ParseFromString(data)
    return proto


def human_bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if abs(n) < 1024 or unit == "TiB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1024
    return f"{n} B"


__all__ = [
    "SUBMISSION_ROLLOUTS", "SUBMISSION_STEPS", "SubmissionError", "MetadataError", "Problem", "SubmissionMetadata",
    "sim_agent_ids", "check_rollouts", "to_scenario_rollouts", "from_scenario_rollouts", "export_rollouts",
    "write_scenario_rollouts", "read_scenario_rollouts", "rollout_path", "list_rollout_files",
    "check_scenario_rollouts", "metadata_problems", "load_metadata", "metadata_from_proto", "plan_shards",
    "metadata_path", "package_submission", "iter_archive_members", "iter_archive_shards", "parse_shard", "shard_name",
    "human_bytes",
]
