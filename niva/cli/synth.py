"""``niva synth``: generate the synthetic WOMD-format data set (real ``Scenario`` protos in WOMD's shard layout).

    niva synth --out data/synth --profile default --workers 2
    niva synth --out /tmp/s --train 200 --val 32 --test 16 --seed 7 --workers 4

Explicit counts override the profile's. Deterministic for a seed (same bytes whatever ``--workers``), resumable
per shard (complete shards are skipped), atomic writes. See README "Synthetic data".
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys

from niva.cli.argtypes import non_negative, positive


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from niva.data.synth.writer import PROFILES

    parser.add_argument("--out", required=True, help="output folder (WOMD layout: training/, validation/, testing/)")
    parser.add_argument("--profile", choices=sorted(PROFILES), default="default",
                        help="sizes and options: tiny (tests), default (make data), large (training experiments)")
    parser.add_argument("--train", type=non_negative, default=None, metavar="N",
                        help="training scenarios (overrides profile)")
    parser.add_argument("--val", type=non_negative, default=None, metavar="N", help="validation scenarios")
    parser.add_argument("--test", type=non_negative, default=None, metavar="N", help="testing scenarios")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=positive, default=1, help="parallel worker processes")
    parser.add_argument("--shard-size", type=positive, default=None, metavar="N",
                        help="scenarios per shard (default 64; WOMD's own shards hold about 500)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace a data set in --out that was made with other parameters or generator version")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from niva.data.synth.writer import ManifestMismatchError
    from niva.jobs.synth import synth

    try:
        summary = synth(args.out, profile=args.profile, train=args.train, val=args.val, test=args.test,
                        seed=args.seed, workers=args.workers, shard_size=args.shard_size, overwrite=args.overwrite,
                        progress=not args.no_progress)
    except ManifestMismatchError as exc:
        print(f"niva synth: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(dataclasses.asdict(summary)))
    return 0
