"""``niva evaluate`` as a function: score a folder of rollouts against its scenarios and write ``reports/<run>/``.

Resumable: per-scenario results are appended to ``<out>/scoring/<engine>-<config>.jsonl`` as they finish, so
rerunning the same call after a crash or Ctrl-C only scores what is left.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from niva.jobs.echo import LOGGING, Echo
from niva.jobs.prepare import DEFAULT_SYNTH_DIR

if TYPE_CHECKING:
    from niva.executor import Executor
    from niva.wosac.scoring import ScoringResult


def default_out(rollouts_dir: Path) -> Path:
    """``X/<policy>/rollouts`` -> ``X/<policy>`` (the runner's layout); any other folder -> ``reports/<name>``."""
    rollouts_dir = rollouts_dir.resolve()
    if rollouts_dir.name == "rollouts":
        return rollouts_dir.parent
    return Path("reports") / rollouts_dir.name


def infer_policy(rollouts_dir: Path) -> str:
    """The runner's manifest name, else the folder layout's."""
    from niva.wosac.report import read_run_manifest

    name = read_run_manifest(rollouts_dir).get("policy")
    if name:
        return str(name)
    rollouts_dir = rollouts_dir.resolve()
    return rollouts_dir.parent.name if rollouts_dir.name == "rollouts" else rollouts_dir.name


def evaluate(rollouts: Path, data=None, out: Path | None = None, policy: str | None = None, config: str = "2024",
             engine: str | None = None, workers: int = 1, max_scenarios: int | None = None,
             official_sample: float | None = None, num_parameters: int | None = None, bootstrap: int = 1000,
             seed: int = 0, progress: bool = True, skip_corrupt: bool = False,
             executor: "Executor | None" = None) -> "tuple[dict[str, Any], ScoringResult]":
    """Score + report; returns (metrics document, ScoringResult). Raises ScoringInterrupted on a crash.

    ``data``: the scenarios (default: the synthetic validation split); ``out``: the report folder (default
    :func:`default_out`); ``policy``: its name in the tables (default :func:`infer_policy`). ``executor``: a
    :mod:`niva.executor` executor (None: this machine's pools, ``workers`` processes)."""
    from niva.wosac.report import write_run_report
    from niva.wosac.scoring import score_dataset

    if data is None:
        from niva.data.womd import split_glob

        data = split_glob(DEFAULT_SYNTH_DIR, "validation")
    out = out or default_out(rollouts)
    policy = policy or infer_policy(rollouts)
    engine = engine or "official"  # the hook: eval-val passes its own choice once the fast engine lands
    result = score_dataset(rollouts, data, config=config, engine=engine, workers=workers, store_dir=out / "scoring",
                           max_scenarios=max_scenarios, official_sample=official_sample, sample_seed=seed,
                           progress=progress, skip_corrupt=skip_corrupt, executor=executor)
    if not result.records:
        raise RuntimeError(
            f"no scenario could be scored (rollouts {rollouts}, data {data}): "
            f"{len(result.missing_rollouts)} scenarios without rollouts, {len(result.errors)} errors"
            + (f"; first error: {result.errors[0]['error']}" if result.errors else "")
        )
    doc = write_run_report(out, result, config=config, policy=policy, data=data, rollouts_dir=rollouts,
                           num_parameters=num_parameters, n_resamples=bootstrap, seed=seed)
    return doc, result


def report_doc(doc: dict[str, Any], out: Path, echo: Echo = LOGGING) -> None:
    """The run's buckets with their CIs, the engines' parity and the failures, as every scoring job reports them."""
    from niva.wosac.aggregate import BUCKET_NAMES

    echo.say(f"{doc['policy']}: {doc['n_scenarios']} scenarios, config {doc['config']}, engine {doc['engine']}")
    for name in BUCKET_NAMES:
        e = doc[name]
        echo.say(f"  {name:40s} {e['value']:.4f}  [{e['ci95'][0]:.4f}, {e['ci95'][1]:.4f}]")
    parity = doc.get("parity")
    if parity:
        meta = parity["max_abs_diff"]["metametric"]["max_abs_diff"]
        worst = max(parity["max_abs_diff"].items(), key=lambda kv: kv[1]["max_abs_diff"])
        echo.say(f"  parity fast vs official on {parity['n_scenarios_compared']} scenario(s): max |diff| metametric "
                 f"{meta:.2e}, largest field {worst[0]} {worst[1]['max_abs_diff']:.2e}")
        if "within_tolerance" in parity:
            echo.say("  parity verdict: " + ("within the fast engine's tolerances" if parity["within_tolerance"] else
                                             "OVER TOLERANCE in " + ", ".join(parity["over_tolerance"])))
    if doc["tl_guard"]["n_scenarios"]:
        echo.say(f"  traffic-light guard applied to {doc['tl_guard']['n_scenarios']} scenario(s)")
    for err in doc["errors"]["items"][:5]:
        echo.warn(f"  FAILED {err['scenario_id']}: {err['error']}")
    echo.say(f"  report: {out}/metrics.json, {out}/summary.md, {out}/scenario_metrics.parquet")
