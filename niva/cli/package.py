"""``niva package``: per-scenario rollout files -> a leaderboard-ready submission tar.gz."""

from __future__ import annotations

import argparse

from niva.cli.argtypes import float_above, non_negative

_positive = float_above(0)


def _shard_mb(text: str) -> float:
    """``--max-shard-mb``: positive and under the 2 GiB protobuf limit (a usage error, not a traceback)."""
    from niva.wosac.submission_archive import PROTOBUF_LIMIT_BYTES

    value = _positive(text)
    if value * 2**20 >= PROTOBUF_LIMIT_BYTES:
        raise argparse.ArgumentTypeError(f"must be under 2048 (the protobuf limit on one shard), got {text}")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--rollouts", required=True, help="folder of <scenario_id>.binproto files (OUT/rollouts)")
    parser.add_argument("--out", required=True, help="archive to write, e.g. submissions/niva.tar.gz")
    parser.add_argument("--metadata", default=None,
                        help="submission metadata (YAML/JSON); default configs/submission.yaml of the cwd, "
                             "else of the repository")
    parser.add_argument("--policy", default="", help="policy name for {policy} in the metadata")
    parser.add_argument("--num-parameters", type=non_negative, default=None,
                        help="model parameters, for `num_model_parameters: auto`")
    parser.add_argument("--max-shard-mb", type=_shard_mb, default=512, help="largest shard (protobuf limit: 2048)")
    parser.add_argument("--allow-placeholders", action="store_true",
                        help="accept CHANGE-ME metadata (a dry run that will not be uploaded)")
    parser.add_argument("--quiet", action="store_true")


def run(args: argparse.Namespace) -> int:
    from niva.jobs.package import package
    from niva.wosac.submission_archive import human_bytes

    summary = package(args.rollouts, args.out, metadata=args.metadata, policy=args.policy,
                      num_parameters=args.num_parameters, max_shard_mb=args.max_shard_mb,
                      allow_placeholders=args.allow_placeholders, progress=not args.quiet)
    print(f"packaged {summary.num_scenarios} scenarios into {summary.num_shards} shard(s): {summary.archive} "
          f"({human_bytes(summary.archive_bytes)}, {human_bytes(summary.uncompressed_bytes)} uncompressed)")
    return 0
