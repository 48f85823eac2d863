"""``niva eval-val`` (``make eval-val``): data if missing -> rollouts of every policy -> official scores -> tables.

The job is :func:`niva.jobs.eval_val.eval_val` (its module doc says what is written where, and how the default
size follows the scoring engine); everything is resumable.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from niva.cli.argtypes import positive
from niva.cli.options import add_scoring_arguments, comma_list, executor_from_args
from niva.jobs.eval_val import DEFAULT_OUT
from niva.jobs.prepare import DEFAULT_SYNTH_DIR


def add_arguments(parser: argparse.ArgumentParser) -> None:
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


def run(args: argparse.Namespace) -> int:
    from niva.cli.console import CONSOLE
    from niva.executor import ExecutorLost
    from niva.jobs.eval_val import eval_val
    from niva.wosac.scoring import ScoringInterrupted

    started = time.perf_counter()
    executor = executor_from_args(args)  # one cluster (or local:N) for every policy's rollouts and scores
    try:
        with executor:
            result = eval_val(
                womd=args.womd, data_dir=args.data_dir, policies=comma_list(args.policies) if args.policies else None,
                rollouts=args.rollouts, max_scenarios=args.max_scenarios, out=args.out, checkpoint=args.checkpoint,
                rollout_seed=args.rollout_seed, batch_size=args.batch_size, skip_corrupt=args.skip_corrupt,
                config=args.config, workers=args.workers, engine=args.engine, official_sample=args.official_sample,
                bootstrap=args.bootstrap, seed=args.seed, progress=not args.no_progress, executor=executor,
                echo=CONSOLE)
    except (ScoringInterrupted, ExecutorLost) as exc:  # what finished is on disk: a rerun resumes
        print(f"niva eval-val: {exc}", file=sys.stderr)
        return 3
    print()
    print(result.leaderboard["md"].read_text())
    print(f"eval-val done in {time.perf_counter() - started:.0f} s. Reports: {args.out}/<policy>/metrics.json, "
          f"summary.md, scenario_metrics.parquet, plots/; leaderboard: "
          f"{', '.join(str(p) for p in result.leaderboard.values())}")
    return 1 if result.failures else 0
