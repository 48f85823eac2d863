"""``niva eval-val`` as a function (``make eval-val``): data if missing -> rollouts of every policy -> official
scores -> tables.

Everything is resumable: rollouts are skipped when their file exists, scores when their JSONL record exists, so
rerunning after an interruption only does what is left. Outputs, per policy, under ``OUT/<policy>/``: the rollouts
(``rollouts/``, re-scorable and packageable), ``metrics.json``, ``summary.md``, ``scenario_metrics.parquet``/csv
and a few ``plots/``; then ``OUT/leaderboard.{md,tex,csv}``.

Default size: the official engine costs seconds per synthetic scenario here (a minute per real WOMD scenario), so
with the official engine the default validation subset is ``DEFAULT_MAX_SCENARIOS["official"]`` scenarios per
policy - sized to finish in under 15 minutes on 2 cores. When the fast engine is the default (engine ``None``
resolves through ``default_engine()``), the subset grows to ``DEFAULT_MAX_SCENARIOS["fast"]``.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from niva.errors import JobFailed
from niva.jobs.echo import LOGGING, Echo
from niva.jobs.prepare import DEFAULT_SYNTH_DIR

if TYPE_CHECKING:
    from niva.executor import Executor

DEFAULT_OUT = Path("reports/eval-val")
# Scenarios per policy when --max-scenarios is not given, by scoring engine (measured: see README, make eval-val).
DEFAULT_MAX_SCENARIOS: dict[str, int | None] = {"official": 12, "fast": None, "both": 12}
N_PLOTS = 2


# Without --engine: the fast engine scores everything and this fraction (at least 2 scenarios) is re-scored with
# the official engine, so every run carries its own parity evidence (metrics.json "parity").
DEFAULT_OFFICIAL_SAMPLE = 0.05


def default_engine() -> str:
    """The engine eval-val uses when --engine is not given: "both" with ``DEFAULT_OFFICIAL_SAMPLE``.

    The reported numbers then come from the fast engine (``niva.wosac.fast``, held to the official numbers by
    tests/wosac/test_fast_parity.py); ``--engine official`` (ENGINE=official) scores everything with the reference.
    """
    return "both"


@dataclass(frozen=True)
class EvalValResult:
    """What a run produced: ``failures`` counts the policies with a scoring error or failed rollouts."""

    out: Path
    data: str
    policies: list[str]
    failures: int
    leaderboard: dict[str, Path]


def ensure_validation_data(womd: Path | None, data_dir: Path, *, workers: int = 1, progress: bool = True) -> str:
    """The validation glob; generates the default synthetic data set first when it is missing."""
    from niva.data.womd import split_glob
    from niva.jobs.prepare import ensure_synthetic_data, has_shards

    if womd is not None:
        if not has_shards(womd, "validation"):
            raise FileNotFoundError(f"{womd}/validation holds no *.tfrecord-* shards (a WOMD download?)")
        return split_glob(womd, "validation")
    ensure_synthetic_data(data_dir, ["validation"], workers=workers, progress=progress,
                          note=f"eval-val: no synthetic data in {data_dir}; generating the default profile "
                               "(as `make data`)")
    return split_glob(data_dir, "validation")


def choose_policies(policies: Sequence[str] | None, checkpoint: str | None, data_dir: Path, *,
                    progress: bool = True) -> tuple[list[str], str | None]:
    """The policies to run (default: every available one but the diagnostics) and the NIVA checkpoint they use:
    ``checkpoint``, else - when a ``niva*`` policy runs - the default CPU one, made first if missing."""
    from niva.sim.registry import DIAGNOSTIC_POLICIES, available_policies

    names = list(policies) if policies is not None else \
        [p for p in available_policies() if p not in DIAGNOSTIC_POLICIES]
    if any(n.startswith("niva") for n in names) and not checkpoint:
        # As `make submit-test` does: the default CPU checkpoint, trained first on a fresh clone and reused after
        # (`ensure_default_checkpoint` resumes an interrupted training).
        from niva.jobs.prepare import ensure_default_checkpoint

        checkpoint = str(ensure_default_checkpoint(progress=progress, data_dir=data_dir))
    return names, checkpoint


def write_diagnosis(data: str, out: Path, policy: str, max_scenarios: int | None, echo: Echo = LOGGING) -> dict:
    """``OUT/<policy>/diagnose.{json,md}``: where the rollouts differ from the log, per agent type
    (``niva.wosac.diagnose``); the Markdown table goes to ``echo`` too."""
    import json

    from niva.atomic import atomic_write_text
    from niva.wosac.diagnose import diagnose_markdown, diagnose_run
    from niva.wosac.report import json_safe
    from niva.wosac.rollout_folder import rollouts_dir

    doc = diagnose_run(data, rollouts_dir(out), max_scenarios)
    atomic_write_text(out / "diagnose.json", json.dumps(json_safe(doc), indent=1))
    text = diagnose_markdown(doc, f"{policy}: where the rollouts differ from the log, per agent type")
    atomic_write_text(out / "diagnose.md", text)
    echo.say(text)
    return doc


def eval_val(*, womd: Path | None = None, data_dir: Path = DEFAULT_SYNTH_DIR, policies: Sequence[str] | None = None,
             rollouts: int = 32, max_scenarios: int | None = None, out: Path = DEFAULT_OUT,
             checkpoint: str | None = None, rollout_seed: int = 0, batch_size: int = 8, skip_corrupt: bool = False,
             config: str = "2024", workers: int = max(1, os.cpu_count() or 1), engine: str | None = None,
             official_sample: float | None = None, bootstrap: int = 1000, seed: int = 0, progress: bool = True,
             executor: "Executor | None" = None, echo: Echo = LOGGING) -> EvalValResult:
    """Roll out and score every policy (``policies``, default all but the diagnostics) on the validation split of
    ``womd`` (a WOMD download) or of the synthetic set in ``data_dir`` (generated if missing), then write
    ``out/leaderboard.*``. Progress and each policy's scores go to ``echo`` as the run goes (the CLI: the console).

    ``engine`` None: ``default_engine()`` with ``DEFAULT_OFFICIAL_SAMPLE``; ``max_scenarios`` None: sized to the
    engine (``DEFAULT_MAX_SCENARIOS``). Raises :class:`~niva.errors.JobFailed` when the data or the policies
    cannot be prepared, ``ScoringInterrupted`` / ``ExecutorLost`` when a rerun must resume."""
    from niva.data.tfrecord import CorruptRecordError
    from niva.executor import LocalExecutor
    from niva.jobs.evaluate import evaluate, report_doc
    from niva.jobs.rollout_writer import run_rollouts
    from niva.wosac.leaderboard import write_leaderboard
    from niva.wosac.plot import plot_dataset
    from niva.wosac.rollout_folder import rollouts_dir
    from niva.wosac.scoring import ScoringInterrupted

    executor = LocalExecutor() if executor is None else executor
    out = Path(out)
    chosen_engine = engine or default_engine()
    if engine is None and official_sample is None:
        official_sample = DEFAULT_OFFICIAL_SAMPLE
    sized_by = "fast" if (chosen_engine == "both" and official_sample is not None) else chosen_engine
    if max_scenarios is None:
        max_scenarios = DEFAULT_MAX_SCENARIOS.get(sized_by)
    try:
        data = ensure_validation_data(womd, data_dir, workers=workers, progress=progress)
        names, checkpoint = choose_policies(policies, checkpoint, womd if womd is not None else data_dir,
                                            progress=progress)
    except (FileNotFoundError, RuntimeError, ValueError) as exc:
        raise JobFailed(str(exc)) from exc
    if not names:
        raise JobFailed("no policy available")
    engine_label = (chosen_engine if official_sample is None
                    else f"{chosen_engine} (official on a {official_sample:g} sample)")
    echo.say(f"eval-val: data {data}; policies {', '.join(names)}; engine {engine_label}; config {config}; "
             f"{'all' if max_scenarios is None else max_scenarios} scenarios per policy; out {out}; "
             f"executor {executor.describe()}")

    failures = 0
    for name in names:
        policy_out = out / name
        kwargs = {"checkpoint": checkpoint} if (checkpoint and name.startswith("niva")) else {}
        t0 = time.perf_counter()
        summary = run_rollouts(name, data, policy_out, num_rollouts=rollouts, seed=rollout_seed,
                               workers=max(1, workers), max_scenarios=max_scenarios, batch_size=batch_size,
                               policy_kwargs=kwargs, skip_corrupt=skip_corrupt, progress=progress,
                               executor=executor)
        echo.say(f"[{name}] rollouts: {summary.simulated} simulated, {summary.skipped} resumed, "
                 f"{len(summary.failed)} failed ({time.perf_counter() - t0:.0f} s)"
                 + (f"; data: {summary.corrupt.describe()}" if summary.corrupt.count else ""))
        for message in summary.failed[:5]:
            echo.warn(f"  FAILED {message}")
        try:
            doc, result = evaluate(rollouts_dir(policy_out), data, policy_out, name, config=config,
                                   engine=chosen_engine, workers=max(1, workers), max_scenarios=max_scenarios,
                                   official_sample=official_sample, bootstrap=bootstrap, seed=seed,
                                   progress=progress, skip_corrupt=skip_corrupt, executor=executor)
        except (ScoringInterrupted, CorruptRecordError):
            raise  # a rerun resumes / the data itself is damaged: the CLI prints it once (with the --skip-corrupt hint)
        except (FileNotFoundError, ValueError, RuntimeError) as exc:
            echo.warn(f"niva eval-val: [{name}] {exc}")
            failures += 1
            continue
        failures += bool(result.errors or summary.failed)
        report_doc(doc, policy_out, echo)
        write_diagnosis(data, policy_out, name, max_scenarios, echo)
        by_id = {r["scenario_id"]: r for r in result.records}
        plots = plot_dataset(data, rollouts_dir(policy_out), policy_out / "plots", scenario_ids=list(by_id)[:N_PLOTS],
                             metrics_by_id=by_id, policy=name)
        echo.say(f"  plots: {', '.join(str(p) for p in plots)}")

    paths = write_leaderboard([out], out / "leaderboard")
    return EvalValResult(out=out, data=data, policies=names, failures=failures, leaderboard=paths)
