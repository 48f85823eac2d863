"""``niva evaluate``: score a folder of rollouts against its scenarios and write ``reports/<run>/``.

Resumable: per-scenario results are appended to ``<out>/scoring/<engine>-<config>.jsonl`` as they finish, so
rerunning the same command after a crash or Ctrl-C only scores what is left.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from niva.cli.argtypes import non_negative, positive
from niva.cli.options import add_scoring_arguments, executor_from_args


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--rollouts", required=True, type=Path,
                        help="folder of <scenario_id>.binproto ScenarioRollouts (the runner's OUT/<policy>/rollouts)")
    parser.add_argument("--data", default=None,
                        help="scenario TFRecords (glob, file or folder); default: the synthetic validation split")
    parser.add_argument("--out", type=Path, default=None,
                        help="report folder (default: the rollouts' parent for OUT/<policy>/rollouts, "
                             "else reports/<name>)")
    parser.add_argument("--policy", default=None, help="policy name for the tables (default: from the folder layout)")
    parser.add_argument("--num-parameters", type=non_negative, default=None,
                        help="model parameter count for the tables")
    parser.add_argument("--max-scenarios", type=positive, default=None,
                        help="score only the first N scenarios with rollouts")
    parser.add_argument("--skip-corrupt", action="store_true",
                        help="log and skip corrupt records in --data instead of failing")
    add_scoring_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from niva.cli.console import CONSOLE
    from niva.data.tfrecord import CorruptRecordError
    from niva.jobs.evaluate import default_out, evaluate, report_doc
    from niva.wosac.scoring import ScoringInterrupted

    executor = executor_from_args(args)
    out = args.out or default_out(args.rollouts)
    try:
        with executor:
            doc, result = evaluate(
                args.rollouts, args.data, out, args.policy, config=args.config, engine=args.engine,
                workers=args.workers, max_scenarios=args.max_scenarios, official_sample=args.official_sample,
                num_parameters=args.num_parameters, bootstrap=args.bootstrap, seed=args.seed,
                progress=not args.no_progress, skip_corrupt=args.skip_corrupt, executor=executor,
            )
    except ScoringInterrupted as exc:
        print(f"niva evaluate: {exc}", file=sys.stderr)
        return 3
    except CorruptRecordError:
        raise  # the CLI prints it, with the --skip-corrupt hint
    except (FileNotFoundError, ValueError, RuntimeError) as exc:
        print(f"niva evaluate: {exc}", file=sys.stderr)
        return 2
    report_doc(doc, out, CONSOLE)
    return 1 if result.errors else 0
