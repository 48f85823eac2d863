"""``niva eval-val`` (``make eval-val``): data if missing -> rollouts of every policy -> official scores -> tables.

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

import argparse
import sys
import time
from pathlib import Path

from niva.argtypes import positive

DEFAULT_SYNTH_DIR = Path("data/synth")
SYNTH_PROFILE = "default"  # the profile `make data` writes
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
    tests/test_fast_parity.py); ``--engine official`` (ENGINE=official) scores everything with the reference.
    """
    return "both"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from niva.jobs.evaluate_cmd import add_scoring_arguments

    parser.add_argument("--womd", type=Path, default=None,
                        help="a WOMD download (DIR/validation/*.tfrecord-*); default: the synthetic data set")
    parser.add_argument("--data-dir", type=Path, default=DEFAULT_SYNTH_DIR,
                        help="where the synthetic data set lives / is generated (default data/synth)")
    parser.add_argument("--policies", default=None, help="comma-separated policy names (default: every available)")
    parser.add_argument("--rollouts", type=positive, default=32, help="rollouts per scenario (default 32)")
    parser.add_argument("--max-scenarios", type=positive, default=None,
                        help="validation scenarios per policy (default: sized to the engine, see the module doc)")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="output folder (default reports/eval-val)")
    parser.add_argument("--checkpoint", default=None, help="NIVA checkpoint (the niva policy needs one)")
    parser.add_argument("--rollout-seed", type=int, default=0, help="rollout seed")
    parser.add_argument("--batch-size", type=positive, default=8, help="scenarios per policy call")
    parser.add_argument("--skip-corrupt", action="store_true",
                        help="skip corrupt records / invalid scenarios of the data (counted) instead of failing")
    add_scoring_arguments(parser)


def _has_shards(split_dir: Path) -> bool:
    return split_dir.is_dir() and any(".tfrecord" in p.name for p in split_dir.iterdir())


def ensure_validation_data(args: argparse.Namespace) -> str:
    """The validation glob; generates the default synthetic data set first when it is missing."""
    from niva.data.womd import split_glob

    if args.womd is not None:
        if not _has_shards(args.womd / "validation"):
            raise FileNotFoundError(f"{args.womd}/validation holds no *.tfrecord-* shards (a WOMD download?)")
        return split_glob(args.womd, "validation")
    if not _has_shards(args.data_dir / "validation"):
        from niva.data.synth.writer import PROFILES, write_dataset

        print(f"eval-val: no synthetic data in {args.data_dir}; generating the default profile (as `make data`)")
        counts = {k: v for k, v in PROFILES[SYNTH_PROFILE].items() if k != "options"}
        write_dataset(args.data_dir, counts, profile=SYNTH_PROFILE, workers=max(1, args.workers),
                      progress=not args.no_progress)
        if not _has_shards(args.data_dir / "validation"):
            raise RuntimeError(f"niva synth wrote nothing into {args.data_dir}/validation")
    return split_glob(args.data_dir, "validation")


def choose_policies(args: argparse.Namespace) -> list[str]:
    from niva.sim.registry import DIAGNOSTIC_POLICIES, available_policies

    names = [p for p in args.policies.split(",") if p] if args.policies else \
        [p for p in available_policies() if p not in DIAGNOSTIC_POLICIES]
    if any(n.startswith("niva") for n in names) and not args.checkpoint:
        # As `make submit-test` does: the default CPU checkpoint, trained first on a fresh clone and reused after
        # (sampler engineer's hook; `ensure_default_checkpoint` resumes an interrupted training).
        from niva.sim.niva_policy import ensure_default_checkpoint

        data_dir = args.womd if args.womd is not None else args.data_dir
        args.checkpoint = str(ensure_default_checkpoint(progress=not args.no_progress, data_dir=data_dir))
    return names


def write_diagnosis(data: str, out: Path, policy: str, max_scenarios: int | None) -> dict:
    """``OUT/<policy>/diagnose.{json,md}``: where the rollouts differ from the log, per agent type
    (``niva.wosac.diagnose``); the Markdown table is printed too."""
    import json

    from niva.atomic import atomic_write_text
    from niva.sim.runner import rollouts_dir
    from niva.wosac.diagnose import diagnose_markdown, diagnose_run
    from niva.wosac.report import json_safe

    doc = diagnose_run(data, rollouts_dir(out), max_scenarios)
    atomic_write_text(out / "diagnose.json", json.dumps(json_safe(doc), indent=1))
    text = diagnose_markdown(doc, f"{policy}: where the rollouts differ from the log, per agent type")
    atomic_write_text(out / "diagnose.md", text)
    print(text)
    return doc


def run(args: argparse.Namespace) -> int:
    from niva.executor import ExecutorLost, executor_from_args

    started = time.perf_counter()
    executor = executor_from_args(args)  # one cluster (or local:N) for every policy's rollouts and scores
    try:
        with executor:
            return _run(args, executor, started)
    except ExecutorLost as exc:
        print(f"niva eval-val: {exc}", file=sys.stderr)
        return 3


def _run(args: argparse.Namespace, executor, started: float) -> int:
    from niva.data.tfrecord import CorruptRecordError
    from niva.jobs.evaluate_cmd import evaluate, print_doc
    from niva.sim.runner import rollouts_dir, run_rollouts
    from niva.wosac.leaderboard import write_leaderboard
    from niva.wosac.plot import plot_dataset
    from niva.wosac.scoring import ScoringInterrupted

    engine = args.engine or default_engine()
    official_sample = args.official_sample
    if args.engine is None and official_sample is None:
        official_sample = DEFAULT_OFFICIAL_SAMPLE
    sized_by = "fast" if (engine == "both" and official_sample is not None) else engine
    max_scenarios = args.max_scenarios if args.max_scenarios is not None else DEFAULT_MAX_SCENARIOS.get(sized_by)
    try:
        data = ensure_validation_data(args)
        policies = choose_policies(args)
    except (FileNotFoundError, RuntimeError, ValueError) as exc:
        print(f"niva eval-val: {exc}", file=sys.stderr)
        return 2
    if not policies:
        print("niva eval-val: no policy available", file=sys.stderr)
        return 2
    engine_label = engine if official_sample is None else f"{engine} (official on a {official_sample:g} sample)"
    print(f"eval-val: data {data}; policies {', '.join(policies)}; engine {engine_label}; config {args.config}; "
          f"{'all' if max_scenarios is None else max_scenarios} scenarios per policy; out {args.out}; "
          f"executor {executor.describe()}")

    failures = 0
    for name in policies:
        out = args.out / name
        kwargs = {"checkpoint": args.checkpoint} if (args.checkpoint and name.startswith("niva")) else {}
        t0 = time.perf_counter()
        summary = run_rollouts(name, data, out, num_rollouts=args.rollouts, seed=args.rollout_seed,
                               workers=max(1, args.workers), max_scenarios=max_scenarios,
                               batch_size=args.batch_size, policy_kwargs=kwargs, skip_corrupt=args.skip_corrupt,
                               progress=not args.no_progress, executor=executor)
        print(f"[{name}] rollouts: {summary.simulated} simulated, {summary.skipped} resumed, "
              f"{len(summary.failed)} failed ({time.perf_counter() - t0:.0f} s)"
              + (f"; data: {summary.corrupt.describe()}" if summary.corrupt.count else ""))
        for message in summary.failed[:5]:
            print(f"  FAILED {message}", file=sys.stderr)
        try:
            doc, result = evaluate(rollouts_dir(out), data, out, name, config=args.config, engine=engine,
                                   workers=max(1, args.workers), max_scenarios=max_scenarios,
                                   official_sample=official_sample, bootstrap=args.bootstrap, seed=args.seed,
                                   progress=not args.no_progress, skip_corrupt=args.skip_corrupt,
                                   executor=executor)
        except ScoringInterrupted as exc:
            print(f"niva eval-val: {exc}", file=sys.stderr)
            return 3
        except CorruptRecordError:
            raise  # the data itself is damaged: the CLI prints it once, with the --skip-corrupt hint
        except (FileNotFoundError, ValueError, RuntimeError) as exc:
            print(f"niva eval-val: [{name}] {exc}", file=sys.stderr)
            failures += 1
            continue
        failures += bool(result.errors or summary.failed)
        print_doc(doc, out)
        write_diagnosis(data, out, name, max_scenarios)
        by_id = {r["scenario_id"]: r for r in result.records}
        plots = plot_dataset(data, rollouts_dir(out), out / "plots", scenario_ids=list(by_id)[:N_PLOTS],
                             metrics_by_id=by_id, policy=name)
        print(f"  plots: {', '.join(str(p) for p in plots)}")

    paths = write_leaderboard([args.out], args.out / "leaderboard")
    print()
    print(paths["md"].read_text())
    print(f"eval-val done in {time.perf_counter() - started:.0f} s. Reports: {args.out}/<policy>/metrics.json, "
          f"summary.md, scenario_metrics.parquet, plots/; leaderboard: {', '.join(str(p) for p in paths.values())}")
    return 1 if failures else 0
