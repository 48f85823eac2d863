"""``niva package``: per-scenario rollout files -> a leaderboard-ready submission tar.gz."""

from __future__ import annotations

import argparse

from niva.argtypes import float_above, non_negative

_positive = float_above(0)


def _shard_mb(text: str) -> float:
    """``--max-shard-mb``: positive and under the 2 GiB protobuf limit (a usage error, not a traceback)."""
    from niva.wosac.submission import PROTOBUF_LIMIT_BYTES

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
    from pathlib import Path

    from niva.wosac.submission import human_bytes, list_rollout_files, load_metadata, metadata_path, package_submission

    root = Path(args.rollouts)
    if (root / "rollouts").is_dir() and not list_rollout_files(root):
        root = root / "rollouts"
    files = list_rollout_files(root)
    if not files:  # before the metadata, whose errors would hide the real problem: there is nothing to package
        state = ("no such folder" if not root.exists() else "not a folder" if not root.is_dir()
                 else "no *.binproto files there")
        raise FileNotFoundError(f"no rollout files in {root} ({state}): run `niva rollout --policy POLICY "
                                "--data TEST_GLOB --out DIR` first, then pass --rollouts DIR")
    num_params = args.num_parameters
    if num_params is None:
        num_params = _num_parameters_from_manifest(root)
    metadata = load_metadata(metadata_path(args.metadata), num_model_parameters=num_params, policy=args.policy,
                             allow_placeholders=args.allow_placeholders)
    summary = package_submission(files, args.out, metadata,
                                 max_shard_bytes=int(args.max_shard_mb * 2**20), progress=not args.quiet)
    print(f"packaged {summary.num_scenarios} scenarios into {summary.num_shards} shard(s): {summary.archive} "
          f"({human_bytes(summary.archive_bytes)}, {human_bytes(summary.uncompressed_bytes)} uncompressed)")
    return 0


def _num_parameters_from_manifest(root) -> int | None:
    """The policy's parameter count as the rollout run recorded it (``_run.json``), if any."""
    import json

    from niva.sim.runner import RUN_FILE
    from niva.wosac.submission import MetadataError

    path = root / RUN_FILE
    if not path.exists():
        return None
    try:
        settings = json.loads(path.read_text()).get("policy_settings", {})
    except (ValueError, AttributeError) as exc:
        raise MetadataError(f"{path} is not the JSON object `niva rollout` writes ({exc}); pass --num-parameters N"
                            ) from exc
    return settings.get("num_parameters")
