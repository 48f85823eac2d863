"""``niva package`` as a function: per-scenario rollout files -> a leaderboard-ready submission tar.gz."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from niva.wosac.submission_archive import PackageSummary


def package(rollouts: str | os.PathLike, out: str | os.PathLike, *, metadata: str | os.PathLike | None = None,
            policy: str = "", num_parameters: int | None = None, max_shard_mb: float = 512,
            allow_placeholders: bool = False, progress: bool = True) -> "PackageSummary":
    """Pack the ``<scenario_id>.binproto`` files of ``rollouts`` (or of its ``rollouts/`` folder) into the archive
    ``out`` with the metadata file ``metadata`` (default ``configs/submission.yaml``). ``num_parameters`` None: as
    the rollout run recorded it. Raises ``FileNotFoundError`` when there is nothing to package, ``MetadataError``
    for CHANGE-ME metadata unless ``allow_placeholders``."""
    from niva.wosac.submission import list_rollout_files
    from niva.wosac.submission_archive import package_submission
    from niva.wosac.submission_metadata import load_metadata, metadata_path

    root = Path(rollouts)
    if (root / "rollouts").is_dir() and not list_rollout_files(root):
        root = root / "rollouts"
    files = list_rollout_files(root)
    if not files:  # before the metadata, whose errors would hide the real problem: there is nothing to package
        state = ("no such folder" if not root.exists() else "not a folder" if not root.is_dir()
                 else "no *.binproto files there")
        raise FileNotFoundError(f"no rollout files in {root} ({state}): run `niva rollout --policy POLICY "
                                "--data TEST_GLOB --out DIR` first, then pass --rollouts DIR")
    if num_parameters is None:
        num_parameters = _num_parameters_from_manifest(root)
    meta = load_metadata(metadata_path(metadata), num_model_parameters=num_parameters, policy=policy,
                         allow_placeholders=allow_placeholders)
    return package_submission(files, out, meta, max_shard_bytes=int(max_shard_mb * 2**20), progress=progress)


def _num_parameters_from_manifest(root: Path) -> int | None:
    """The policy's parameter count as the rollout run recorded it (``_run.json``), if any."""
    from niva.wosac.rollout_folder import RUN_FILE
    from niva.wosac.submission_metadata import MetadataError

    path = root / RUN_FILE
    if not path.exists():
        return None
    try:
        settings = json.loads(path.read_text()).get("policy_settings", {})
    except (ValueError, AttributeError) as exc:
        raise MetadataError(f"{path} is not the JSON object `niva rollout` writes ({exc}); pass --num-parameters N"
                            ) from exc
    return settings.get("num_parameters")
