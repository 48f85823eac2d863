"""The submission metadata: ``configs/submission.yaml`` <-> the ``SimAgentsChallengeSubmission`` metadata fields of
waymo-open-dataset 1.6.7, and the checks of those fields (of a config file before packaging, of every shard of an
archive in ``niva validate-submission``).
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from niva.errors import NivaError
from niva.wosac.submission import Problem, submission_pb2

PLACEHOLDER_MARK = "CHANGE-ME"  # configs/submission.yaml ships with these; the validator refuses them for upload
DEFAULT_METADATA = "configs/submission.yaml"  # relative to the cwd, else to the repository (see metadata_path)


class MetadataError(ValueError, NivaError):
    """The submission metadata file is missing, unreadable or lacks required fields."""


def _metadata_descriptor_fields() -> list[str]:
    fields = submission_pb2().SimAgentsChallengeSubmission.DESCRIPTOR.fields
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
