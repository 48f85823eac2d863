"""``niva submit-test`` as a function: roll a policy out on the test split, package and validate a leaderboard archive.

With the default synthetic data (``data/synth/testing``, generated as ``niva synth`` makes it if missing) the
archive is a dry run of the real thing, and it is also scored against the hidden futures
(``data/synth/testing_hidden``) with the official metrics - the number the leaderboard would print. With ``womd``
(a real download) the archive in ``submissions/`` is the one to upload; there is no local score (the test futures
are Waymo's secret).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from niva.errors import JobFailed
from niva.jobs.echo import LOGGING, Echo
from niva.jobs.prepare import DEFAULT_SYNTH_DIR

if TYPE_CHECKING:
    from niva.executor import Executor


@dataclass(frozen=True)
class SubmitTestResult:
    """``ok``: every rollout written, the archive valid and (synthetic) every scenario scored; ``metrics``: the
    synthetic score's metrics document (None without one)."""

    archive: Path
    ok: bool
    metrics: dict[str, Any] | None = None


def _synthetic_test_glob(data_dir: Path, workers: int) -> str:
    """The synthetic test split, generated first (as `niva synth` makes it) if it is missing."""
    from niva.data.womd import split_glob
    from niva.jobs.prepare import ensure_synthetic_data

    ensure_synthetic_data(data_dir, ["testing"], workers=workers,
                          note=f"no synthetic test split under {data_dir}: generating it (niva synth)")
    return split_glob(data_dir, "testing")


def submit_test(policy: str, *, policy_kwargs: Mapping[str, Any] | None = None, womd: str | os.PathLike | None = None,
                out: str | os.PathLike = "submissions", metadata: str | os.PathLike | None = None,
                max_shard_mb: float = 512, config: str = "2024", engine: str | None = None, score: bool = True,
                num_rollouts: int = 32, seed: int = 0, workers: int = 1, max_scenarios: int | None = None,
                batch_size: int = 8, skip_corrupt: bool = False, progress: bool = True,
                executor: "Executor | None" = None, echo: Echo = LOGGING) -> SubmitTestResult:
    """Roll ``policy`` (built with ``policy_kwargs``; ``niva`` without a checkpoint: the default CPU one, trained
    first if missing) out on the test split into ``out/<policy>/``, package ``out/<policy>.tar.gz``, validate it
    and, on the synthetic data unless ``score`` is False, score it against the hidden futures. Each stage reports a
    ``[n/4]`` line to ``echo`` as it starts (the CLI: the console). A stage that fails on its input raises
    :class:`~niva.errors.JobFailed` naming it."""
    from niva.data.womd import split_glob
    from niva.jobs.rollout import rollout
    from niva.jobs.rollout_writer import RunConfigMismatch
    from niva.sim.registry import get_policy
    from niva.wosac.submission import SUBMISSION_ROLLOUTS, SubmissionError, rollout_path
    from niva.wosac.submission_archive import package_submission
    from niva.wosac.submission_metadata import MetadataError, load_metadata, metadata_path
    from niva.wosac.validate import validate_archive

    synthetic = womd is None
    if num_rollouts != SUBMISSION_ROLLOUTS:
        raise JobFailed(f"a submission needs {SUBMISSION_ROLLOUTS} rollouts, not {num_rollouts}")
    kwargs = dict(policy_kwargs or {})
    try:
        if policy == "niva" and "checkpoint" not in kwargs:
            # As `make eval-val` does: the default CPU checkpoint, trained first on a fresh clone.
            from niva.jobs.prepare import ensure_default_checkpoint

            kwargs["checkpoint"] = str(ensure_default_checkpoint(
                progress=progress, data_dir=DEFAULT_SYNTH_DIR if synthetic else womd))
        built = get_policy(policy, **kwargs)
    except (KeyError, TypeError, ValueError, FileNotFoundError) as exc:
        raise JobFailed(f"error: {exc}") from exc
    if built.uses_logged_future:
        raise JobFailed(f"policy {policy} replays the logged future; the test split has none and such a policy may "
                        "not be submitted (it is a reference row of `make eval-val` only)")
    try:
        test_glob = _synthetic_test_glob(DEFAULT_SYNTH_DIR, workers) if synthetic else split_glob(womd, "testing")
    except FileNotFoundError as exc:
        raise JobFailed(f"error: {exc}") from exc
    out_root = Path(out)
    work = out_root / policy
    archive = out_root / f"{policy}.tar.gz"
    echo.say(f"[1/4] rollouts of {policy} on {test_glob} -> {work / 'rollouts'}")
    try:
        summary = rollout(policy, test_glob, work, built=built, policy_kwargs=kwargs, num_rollouts=num_rollouts,
                          seed=seed, workers=workers, max_scenarios=max_scenarios, batch_size=batch_size,
                          skip_corrupt=skip_corrupt, progress=progress, executor=executor)
    except (RunConfigMismatch, FileNotFoundError, ValueError) as exc:  # settings, paths, data unfit for the policy
        raise JobFailed(f"error: {exc}") from exc
    echo.say(f"      {summary.simulated} simulated, {summary.skipped} resumed"
             + (f", {summary.ms_per_scenario:.1f} ms/scenario" if summary.simulated else "")
             + (f"; data: {summary.corrupt.describe()}" if summary.corrupt.count else ""))
    if summary.failed:
        for message in summary.failed:
            echo.warn(f"      FAILED {message}")
        return SubmitTestResult(archive=archive, ok=False)
    echo.say(f"[2/4] package -> {archive}")
    try:
        meta = load_metadata(metadata_path(metadata), num_model_parameters=built.num_parameters, policy=policy,
                             allow_placeholders=synthetic)
        # Exactly the scenarios of this run's data (not stale files of an earlier, larger run in the same folder).
        files = [rollout_path(work / "rollouts", sid) for sid in summary.scenario_ids]
        packed = package_submission(files, archive, meta, max_shard_bytes=int(max_shard_mb * 2**20),
                                    progress=progress)
    except (MetadataError, SubmissionError) as exc:
        raise JobFailed(f"error: {exc}") from exc
    echo.say(f"      {packed.num_scenarios} scenarios in {packed.num_shards} shard(s)")
    echo.say(f"[3/4] validate {archive} against {test_glob}" + (" (a synthetic dry run: placeholder metadata only "
                                                                 "warns)" if synthetic else ""))
    report = validate_archive(archive, test_glob, allow_placeholders=synthetic, max_scenarios=max_scenarios,
                              progress=progress)
    echo.say(report.format())
    if not report.ok:
        return SubmitTestResult(archive=archive, ok=False)
    if not synthetic:
        echo.say(f"[4/4] ready to upload: {archive} (no local score: the WOMD test futures are not public)")
        return SubmitTestResult(archive=archive, ok=True)
    if not score:
        echo.say("[4/4] synthetic score skipped (--no-score)")
        return SubmitTestResult(archive=archive, ok=True)
    from niva.data.synth.writer import HIDDEN_DIR  # where `niva synth` keeps the test split's futures
    from niva.jobs.evaluate import evaluate, report_doc

    hidden = str(DEFAULT_SYNTH_DIR / HIDDEN_DIR)
    echo.say(f"[4/4] score against the hidden synthetic futures {hidden} (official metrics, config {config})")
    try:
        doc, result = evaluate(work / "rollouts", hidden, work, policy, config=config, engine=engine,
                               workers=workers, max_scenarios=max_scenarios, num_parameters=built.num_parameters,
                               progress=progress, executor=executor)
    except (FileNotFoundError, ValueError, RuntimeError) as exc:
        raise JobFailed(f"scoring failed: {exc}") from exc
    report_doc(doc, work, echo)
    echo.say(f"archive: {archive}")
    return SubmitTestResult(archive=archive, ok=not result.errors, metrics=doc)
