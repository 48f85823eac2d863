"""``niva evaluate``: score a folder of rollouts against its scenarios and write ``reports/<run>/``.

Resumable: per-scenario results are appended to ``<out>/scoring/<engine>-<config>.jsonl`` as they finish, so
rerunning the same command after a crash or Ctrl-C only scores what is left.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from niva.argtypes import bootstrap_count, non_negative, positive
from niva.executor import add_executor_arguments

DEFAULT_DATA_DIR = "data/synth"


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


def add_scoring_arguments(parser: argparse.ArgumentParser) -> None:
    """Options shared with ``niva eval-val``."""
    parser.add_argument("--config", default="2024", help="metric config: 2024, 2025 or a textproto path (default 2024)")
    parser.add_argument("--workers", type=positive, default=max(1, (os.cpu_count() or 1)),
                        help="official-engine worker processes (default: CPU count)")
    parser.add_argument("--engine", choices=("official", "fast", "both"), default=None,
                        help="official (the reference; default), fast (niva.wosac.fast) or both (parity evidence)")
    parser.add_argument("--official-sample", type=float, default=None,
                        help="engine both: re-score only this fraction (>= 2 scenarios) with the official engine")
    parser.add_argument("--bootstrap", type=bootstrap_count, default=1000, help="bootstrap resamples for the 95%% CIs")
    parser.add_argument("--seed", type=int, default=0, help="bootstrap / sampling seed")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_executor_arguments(parser)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--rollouts", required=True, type=Path,
                        help="folder of <scenario_id>.binproto ScenarioRollouts (the runner's OUT/<policy>/rollouts)")
    parser.add_argument("--data", default=None,
                        help="scenario TFRecords (glob, file or folder); default: the synthetic validation split")
    parser.add_argument("--out", type=Path, default=None,
                        help="report folder (default: the rollouts' parent for OUT/<policy>/rollouts, "
                             "else reports/<name>)")
    parser.add_argument("--policy", default=None, help="policy name for the tables (default: from the folder layout)")
    parser.add_argument("--num-parameters", type=non_negative, default=None, help="model parameter count for the tables")
    parser.add_argument("--max-scenarios", type=positive, default=None,
                        help="score only the first N scenarios with rollouts")
    parser.add_argument("--skip-corrupt", action="store_true",
                        help="log and skip corrupt records in --data instead of failing")
    add_scoring_arguments(parser)


def evaluate(rollouts: Path, data, out: Path, policy: str, config: str = "2024", engine: str | None = None,
             workers: int = 1, max_scenarios: int | None = None, official_sample: float | None = None,
             num_parameters: int | None = None, bootstrap: int = 1000, seed: int = 0, progress: bool = True,
             skip_corrupt: bool = False, executor=None):
    """Score + report; returns (metrics document, ScoringResult). Raises ScoringInterrupted on a crash.
    ``executor``: a :mod:`niva.executor` executor (None: this machine's pools, ``workers`` processes)."""
    from niva.wosac.report import write_run_report
    from niva.wosac.scoring import score_dataset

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


def print_doc(doc, out: Path) -> None:
    from niva.wosac.aggregate import BUCKET_NAMES

    print(f"{doc['policy']}: {doc['n_scenarios']} scenarios, config {doc['config']}, engine {doc['engine']}")
    for name in BUCKET_NAMES:
        e = doc[name]
        print(f"  {name:40s} {e['value']:.4f}  [{e['ci95'][0]:.4f}, {e['ci95'][1]:.4f}]")
    parity = doc.get("parity")
    if parity:
        meta = parity["max_abs_diff"]["metametric"]["max_abs_diff"]
        worst = max(parity["max_abs_diff"].items(), key=lambda kv: kv[1]["max_abs_diff"])
        print(f"  parity fast vs official on {parity['n_scenarios_compared']} scenario(s): max |diff| metametric "
              f"{meta:.2e}, largest field {worst[0]} {worst[1]['max_abs_diff']:.2e}")
        if "within_tolerance" in parity:
            print("  parity verdict: " + ("within the fast engine's tolerances" if parity["within_tolerance"] else
                                          "OVER TOLERANCE in " + ", ".join(parity["over_tolerance"])))
    if doc["tl_guard"]["n_scenarios"]:
        print(f"  traffic-light guard applied to {doc['tl_guard']['n_scenarios']} scenario(s)")
    for err in doc["errors"]["items"][:5]:
        print(f"  FAILED {err['scenario_id']}: {err['error']}", file=sys.stderr)
    print(f"  report: {out}/metrics.json, {out}/summary.md, {out}/scenario_metrics.parquet")


def run(args: argparse.Namespace) -> int:
    from niva.data.tfrecord import CorruptRecordError
    from niva.executor import executor_from_args
    from niva.wosac.scoring import ScoringInterrupted

    executor = executor_from_args(args)
    data = args.data
    if data is None:
        from niva.data.womd import split_glob

        data = split_glob(DEFAULT_DATA_DIR, "validation")
    out = args.out or default_out(args.rollouts)
    try:
        with executor:
            doc, result = evaluate(
                args.rollouts, data, out, args.policy or infer_policy(args.rollouts), config=args.config,
                engine=args.engine, workers=args.workers, max_scenarios=args.max_scenarios,
                official_sample=args.official_sample, num_parameters=args.num_parameters, bootstrap=args.bootstrap,
                seed=args.seed, progress=not args.no_progress, skip_corrupt=args.skip_corrupt, executor=executor,
            )
    except ScoringInterrupted as exc:
        print(f"niva evaluate: {exc}", file=sys.stderr)
        return 3
    except CorruptRecordError:
        raise  # the CLI prints it, with the --skip-corrupt hint
    except (FileNotFoundError, ValueError, RuntimeError) as exc:
        print(f"niva evaluate: {exc}", file=sys.stderr)
        return 2
    print_doc(doc, out)
    return 1 if result.errors else 0
