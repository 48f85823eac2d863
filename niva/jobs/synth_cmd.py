"""``niva synth``: generate the synthetic WOMD-format data set (real ``Scenario`` protos in WOMD's shard layout).

    niva synth --out data/synth --profile default --workers 2
    niva synth --out /tmp/s --train 200 --val 32 --test 16 --seed 7 --workers 4

Explicit counts override the profile's. Deterministic for a seed (same bytes whatever ``--workers``), resumable
per shard (complete shards are skipped), atomic writes. See README "Synthetic data".
"""

from __future__ import annotations

import argparse
import json
import sys

from niva.argtypes import non_negative, positive


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from niva.data.synth.writer import PROFILES

    parser.add_argument("--out", required=True, help="output folder (WOMD layout: training/, validation/, testing/)")
    parser.add_argument("--profile", choices=sorted(PROFILES), default="default",
                        help="sizes and options: tiny (tests), default (make data), large (training experiments)")
    parser.add_argument("--train", type=non_negative, default=None, metavar="N", help="training scenarios (overrides profile)")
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
    from niva.data.synth.writer import PROFILES, SCENARIOS_PER_SHARD, ManifestMismatchError, write_dataset

    prof = PROFILES[args.profile]
    counts = {
        "training": prof["training"] if args.train is None else args.train,
        "validation": prof["validation"] if args.val is None else args.val,
        "testing": prof["testing"] if args.test is None else args.test,
    }
    if any(c < 0 for c in counts.values()) or (args.shard_size is not None and args.shard_size < 1):
        print("niva synth: counts must be >= 0 and --shard-size >= 1", file=sys.stderr)
        return 2
    try:
        manifest = write_dataset(args.out, counts, seed=args.seed, profile=args.profile,
                                 workers=max(1, args.workers), progress=not args.no_progress,
                                 scenarios_per_shard=args.shard_size or SCENARIOS_PER_SHARD,
                                 overwrite=args.overwrite)
    except ManifestMismatchError as exc:
        print(f"niva synth: {exc}", file=sys.stderr)
        return 2
    elapsed = manifest.pop("_elapsed_s")
    generated = manifest.pop("_generated_shards")
    total = sum(manifest["counts"].values())
    print(json.dumps({"out": str(args.out), "counts": manifest["counts"], "shards": manifest["shards"],
                      "generated_shards": generated, "elapsed_s": round(elapsed, 1),
                      "scenarios_per_s": round(total / elapsed, 1) if generated and elapsed > 0 else None}))
    return 0
