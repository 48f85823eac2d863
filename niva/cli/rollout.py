"""``niva rollout``: roll a policy out on a data set into ``OUT/rollouts/<scenario_id>.binproto`` (resumable)."""

from __future__ import annotations

import argparse
import sys

from niva.cli.options import (
    add_executor_arguments,
    add_niva_arguments,
    add_policy_arguments,
    comma_list,
    executor_from_args,
    policy_kwargs,
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_policy_arguments(parser)
    parser.add_argument("--data", default=None, help="glob, file, directory or comma-separated list of shards")
    parser.add_argument("--out", default=None, help="output folder (rollouts go to OUT/rollouts/)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--list-policies", action="store_true", help="print the available policies and exit")
    add_executor_arguments(parser)
    add_niva_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from niva.data.tfrecord import CorruptRecordError
    from niva.executor import ExecutorLost
    from niva.jobs.rollout import rollout
    from niva.jobs.rollout_writer import RunConfigMismatch
    from niva.sim.registry import available_policies, get_policy

    if args.list_policies:
        for name in available_policies():
            print(name)
        return 0
    given = (("--policy", args.policy), ("--data", args.data), ("--out", args.out))
    missing = [opt for opt, value in given if not value]
    if missing:
        print(f"niva rollout: {', '.join(missing)} required (policies: --list-policies)", file=sys.stderr)
        return 2
    kwargs = policy_kwargs(args)
    try:
        policy = get_policy(args.policy, **kwargs)
    except (KeyError, TypeError, ValueError, FileNotFoundError) as exc:
        print(f"niva rollout: {exc}", file=sys.stderr)
        return 2
    executor = executor_from_args(args)  # a bad --executor/--scheduler is a one-line error before any work
    try:
        with executor:
            summary = rollout(args.policy, comma_list(args.data), args.out, built=policy, policy_kwargs=kwargs,
                              num_rollouts=args.rollouts, seed=args.seed, workers=args.workers,
                              max_scenarios=args.max_scenarios, batch_size=args.batch_size,
                              skip_corrupt=args.skip_corrupt, progress=not args.quiet, executor=executor)
    except ExecutorLost as exc:
        print(f"niva rollout: {exc}", file=sys.stderr)
        return 3
    except CorruptRecordError:
        raise  # the CLI prints it, with the --skip-corrupt hint
    except (RunConfigMismatch, FileNotFoundError, ValueError) as exc:  # settings, paths, data unfit for the policy
        print(f"niva rollout: {exc}", file=sys.stderr)
        return 2
    print(f"rollouts: {summary.simulated} simulated, {summary.skipped} already there (resumed), "
          f"{len(summary.failed)} failed -> {summary.out_dir}")
    if summary.simulated:
        print(f"policy time: {summary.ms_per_scenario:.1f} ms/scenario ({args.rollouts} rollouts x 80 steps); "
              f"wall {summary.wall_seconds:.1f} s")
    if summary.corrupt.count:
        print(f"niva rollout: {summary.corrupt.describe()}", file=sys.stderr)
    for message in summary.failed:
        print(f"  FAILED {message}")
    return 1 if summary.failed else 0
