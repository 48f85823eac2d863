"""``niva rollout``: roll a policy out on a data set into ``OUT/rollouts/<scenario_id>.binproto`` (resumable)."""

from __future__ import annotations

import argparse
import sys

from niva.argtypes import positive
from niva.executor import add_executor_arguments


def add_policy_arguments(parser: argparse.ArgumentParser) -> None:
    """The options every job that builds a policy shares (rollout, submit-test, eval-val)."""
    parser.add_argument("--policy", required=False, default=None, help="policy name (`niva rollout --list-policies`)")
    parser.add_argument("--checkpoint", default=None, help="model checkpoint, for learned policies (e.g. niva)")
    parser.add_argument("--rollouts", type=positive, default=32, help="rollouts per scenario (submissions need 32)")
    parser.add_argument("--seed", type=int, default=0, help="run seed (per-scenario seeds derive from it)")
    parser.add_argument("--workers", type=positive, default=1, help="processes, splitting the work by shard")
    parser.add_argument("--max-scenarios", type=positive, default=None, help="only the first N scenarios")
    parser.add_argument("--batch-size", type=positive, default=8, help="scenarios per policy call")
    parser.add_argument("--skip-corrupt", action="store_true",
                        help="skip corrupt records / invalid scenarios instead of failing")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_policy_arguments(parser)
    parser.add_argument("--data", default=None, help="glob, file, directory or comma-separated list of shards")
    parser.add_argument("--out", default=None, help="output folder (rollouts go to OUT/rollouts/)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--list-policies", action="store_true", help="print the available policies and exit")
    add_executor_arguments(parser)
    from niva.sim.niva_options import add_niva_arguments  # NIVA's options (sampler engineer's hook)

    add_niva_arguments(parser)


def policy_kwargs(args: argparse.Namespace) -> dict:
    from niva.sim.niva_options import niva_policy_kwargs

    base = {"checkpoint": args.checkpoint} if getattr(args, "checkpoint", None) else {}
    return {**base, **niva_policy_kwargs(args)}


def data_arg(value: str) -> list[str]:
    return [v for v in value.split(",") if v]


def run(args: argparse.Namespace) -> int:
    from niva.data.tfrecord import CorruptRecordError
    from niva.executor import ExecutorLost, executor_from_args
    from niva.sim.runner import RunConfigMismatch, run_rollouts

    if args.list_policies:
        from niva.sim.registry import available_policies, registered_policies

        available = available_policies()
        for name in registered_policies():
            print(f"{name}{'' if name in available else '  (not available: its module does not exist yet)'}")
        return 0
    missing = [opt for opt, value in (("--policy", args.policy), ("--data", args.data), ("--out", args.out)) if not value]
    if missing:
        print(f"niva rollout: {', '.join(missing)} required (policies: --list-policies)", file=sys.stderr)
        return 2

    from niva.sim.registry import get_policy

    try:
        policy = get_policy(args.policy, **policy_kwargs(args))
    except (KeyError, TypeError, ValueError, FileNotFoundError) as exc:
        print(f"niva rollout: {exc}", file=sys.stderr)
        return 2
    executor = executor_from_args(args)  # a bad --executor/--scheduler is a one-line error before any work
    try:
        with executor:
            # One local process: hand over the policy already built; workers (local or Dask) build theirs by name.
            summary = run_rollouts(
                policy if args.workers <= 1 and not executor.distributed else args.policy, data_arg(args.data),
                args.out, num_rollouts=args.rollouts, seed=args.seed, workers=args.workers,
                max_scenarios=args.max_scenarios, batch_size=args.batch_size, policy_kwargs=policy_kwargs(args),
                skip_corrupt=args.skip_corrupt, progress=not args.quiet, executor=executor,
            )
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
