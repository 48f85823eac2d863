"""The one place that knows the per-scenario WOSAC rollout format, and the one check of it.

``Rollouts`` (numpy) <-> ``sim_agents_submission_pb2.ScenarioRollouts`` (one file per scenario, written atomically)
and :func:`check_scenario_rollouts`, the per-scenario check that ``niva rollout`` (before a file is written),
``niva package`` (before a file is packed) and ``niva validate-submission`` (every scenario of an archive) share.
The metadata lives in :mod:`niva.wosac.submission_metadata`, the archive in :mod:`niva.wosac.submission_archive`.

Why our own check before the official ``submission_specs.validate_scenario_rollouts``: the official one stops at
the first problem with a message that names neither the scenario nor, for non-finite values, anything at all (it
does not check them). We say which scenario, object, joint scene and step is wrong, then still run the official
check, so nothing it rejects can be written. Only protobuf is imported here (no TensorFlow).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from niva.atomic import atomic_write_bytes
from niva.data.scenario import CURRENT_TIME_INDEX
from niva.errors import NivaError
from niva.sim.rollouts import NUM_FUTURE_STEPS, Rollouts

SUBMISSION_ROLLOUTS = 32  # JointScenes per scenario the server requires
SUBMISSION_STEPS = NUM_FUTURE_STEPS
TRAJECTORY_FIELDS = ("center_x", "center_y", "center_z", "heading")
ROLLOUT_SUFFIX = ".binproto"  # OUT/rollouts/<scenario_id>.binproto


class SubmissionError(ValueError, NivaError):
    """Rollouts that would make an invalid submission. Names the scenario (and object) so it can be fixed."""

    def __init__(self, scenario_id: str, message: str, object_id: int | None = None):
        self.scenario_id = scenario_id
        self.object_id = object_id
        where = f"scenario {scenario_id}" + (f", object {object_id}" if object_id is not None else "")
        super().__init__(f"{where}: {message}")


@dataclass(frozen=True)
class Problem:
    """One defect of a submission, with what to do about it (what the server would only call "Invalid")."""

    kind: str
    where: str
    message: str
    fix: str
    severity: str = "error"  # "error" | "warning"
    object_id: int | None = None  # the object it concerns, so a SubmissionError can name it

    def __str__(self) -> str:
        return f"[{self.severity}] {self.kind}: {self.where}: {self.message} -> {self.fix}"


def submission_pb2():
    """The official ``sim_agents_submission_pb2`` module (imported on first use: listing commands stay fast)."""
    from waymo_open_dataset.protos import sim_agents_submission_pb2

    return sim_agents_submission_pb2


def _specs():
    from waymo_open_dataset.utils.sim_agents import submission_specs

    return submission_specs


def sim_agent_ids(scenario) -> list[int]:
    """The objects the challenge requires simulated (valid at step 10), as the official package lists them."""
    specs = _specs()
    return list(specs.get_sim_agent_ids(scenario, specs.ChallengeType.SIM_AGENTS))


# ------------------------------------------------------------------------------------------- the one check


def check_scenario_rollouts(proto, expected_ids: Sequence[int] | None, where: str,
                            num_rollouts: int = SUBMISSION_ROLLOUTS) -> list[Problem]:
    """Every defect of one ``ScenarioRollouts`` (just converted, read back from disk or from an archive), summarised
    per kind. ``expected_ids`` (the scenario's sim agents) None skips the object checks that need the data."""
    sid = proto.scenario_id or "<no scenario_id>"
    loc = f"{where} scenario {sid}"
    problems: list[Problem] = []
    if not proto.scenario_id:
        problems.append(Problem("scenario_id", where, "a ScenarioRollouts has no scenario_id",
                                "re-export the rollouts with `niva rollout` (it always sets the id)"))
    if len(proto.joint_scenes) != num_rollouts:
        problems.append(Problem("rollout_count", loc,
                                f"{len(proto.joint_scenes)} joint scenes, expected {num_rollouts}",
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
                                fix_rerun + f"; every object valid at step {CURRENT_TIME_INDEX} must be simulated",
                                object_id=oid))
    for oid, n in sorted(extra.items()):
        problems.append(Problem("extra_object", f"{loc} object {oid}",
                                f"object is not a sim agent of this scenario (in {n} joint scene(s))",
                                fix_rerun + f"; simulate only objects valid at step {CURRENT_TIME_INDEX} "
                                "(wrong data split?)",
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


def raise_first_error(problems: Sequence[Problem], scenario_id: str, *, prefix: str = "", scope: str = "this file",
                      with_fix: bool = True) -> None:
    """Raise :class:`SubmissionError` for the first error among ``problems`` (saying how many more ``scope`` holds);
    return when there is none. How ``niva rollout`` and ``niva package`` refuse what the validator would reject."""
    errors = [p for p in problems if p.severity == "error"]
    if not errors:
        return
    first = errors[0]
    more = f" (and {len(errors) - 1} more problem(s) in {scope})" if len(errors) > 1 else ""
    fix = f" -> {first.fix}" if with_fix else ""
    raise SubmissionError(scenario_id, f"{prefix}{first.message}{more}{fix}", first.object_id)


# --------------------------------------------------------------------------------- Rollouts <-> ScenarioRollouts


def to_scenario_rollouts(rollouts: Rollouts, scenario, num_rollouts: int = SUBMISSION_ROLLOUTS):
    """``Rollouts`` -> validated ``ScenarioRollouts`` (raises :class:`SubmissionError`, returns nothing invalid).

    ``scenario`` is the ``scenario_pb2.Scenario`` the rollouts start from (history is enough: only validity at step
    10 decides the sim agents). ``num_rollouts`` other than 32 is for local evaluation only; such files are
    checked scene by scene with the official ``validate_joint_scene`` and can never be packaged.
    """
    sid = rollouts.scenario_id
    if sid != scenario.scenario_id:
        raise SubmissionError(sid, f"rollouts are for scenario {sid}, data is {scenario.scenario_id}")
    ids = rollouts.object_id.tolist()
    for oid in ids:  # the proto field is an int32: a larger id could not even be stored
        if not -(2**31) <= oid < 2**31:
            raise SubmissionError(sid, "object id does not fit the proto's int32 object_id", oid)
    proto = submission_pb2().ScenarioRollouts(scenario_id=sid)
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
    problems = check_scenario_rollouts(proto, sim_agent_ids(scenario), "rollouts", num_rollouts)
    raise_first_error(problems, sid or "<empty>", scope="these rollouts", with_fix=False)
    specs = _specs()
    try:
        if num_rollouts == SUBMISSION_ROLLOUTS:
            specs.validate_scenario_rollouts(proto, scenario, specs.ChallengeType.SIM_AGENTS)
        else:
            for scene in proto.joint_scenes:
                specs.validate_joint_scene(scene, scenario, specs.ChallengeType.SIM_AGENTS)
    except ValueError as exc:  # our checks should have caught it first; never write what the official one rejects
        raise SubmissionError(sid, f"official validation failed: {exc}") from exc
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
    path = Path(path)
    proto = parse_scenario_rollouts(path, path.read_bytes())
    if not proto.scenario_id:
        raise SubmissionError(path.stem, f"{path} has no scenario_id")
    return proto


def list_rollout_files(rollouts_dir: str | os.PathLike) -> list[Path]:
    """The per-scenario rollout files of a directory, sorted by name (sidecars starting with ``_`` or ``.`` skipped)."""
    root = Path(rollouts_dir)
    return sorted(p for p in root.glob(f"*{ROLLOUT_SUFFIX}") if not p.name.startswith(("_", ".")))


def parse_scenario_rollouts(path: Path, payload: bytes):
    """``payload`` (the bytes of rollout file ``path``) -> ``ScenarioRollouts``; :class:`SubmissionError` naming the
    file when it is not one."""
    from google.protobuf.message import DecodeError

    proto = submission_pb2().ScenarioRollouts()
    try:
        proto.ParseFromString(payload)
    except DecodeError as exc:
        raise SubmissionError(path.stem, f"{path} is not a ScenarioRollouts protobuf ({exc})") from exc
    return proto
