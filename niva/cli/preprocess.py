"""``niva preprocess``: Scenario TFRecord shards -> the memory-mapped training cache (resumable)."""

from __future__ import annotations

import argparse
import os
import sys

from niva.cli.argtypes import float_above, positive


def add_arguments(parser: argparse.ArgumentParser) -> None:
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--data", metavar="GLOB", help="Scenario TFRecord files: a glob (quote it), file or directory")
    src.add_argument("--womd", metavar="DIR", help="a WOMD download (DIR/<split>/*.tfrecord-*-of-*); see --split")
    parser.add_argument("--split", default="training", help="with --womd: training | validation | testing")
    parser.add_argument("--out", required=True, metavar="DIR", help="cache directory (one .nsc file per shard)")
    parser.add_argument("--workers", type=positive, default=min(4, os.cpu_count() or 1), help="worker processes")
    parser.add_argument("--map-spacing", type=float_above(0), default=1.0, metavar="M",
                        help="resample map polylines to M metres between points (0 keeps the original points)")
    parser.add_argument("--skip-corrupt", action="store_true",
                        help="log and skip corrupt records / scenarios instead of stopping")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from niva.data.womd import split_glob
    from niva.jobs.preprocess import preprocess

    # Errors (a missing file, a corrupt record without --skip-corrupt) propagate: the CLI prints them, exit 2.
    try:
        pattern = args.data if args.data else split_glob(args.womd, args.split)
    except ValueError as exc:  # an unknown --split
        print(f"niva preprocess: error: {exc}", file=sys.stderr)
        return 2
    manifest = preprocess(pattern, args.out, workers=args.workers, map_spacing=args.map_spacing,
                          skip_corrupt=args.skip_corrupt, progress=not args.no_progress)
    skipped = f"{manifest['num_skipped_records']} corrupt skipped"
    if manifest["num_damaged_regions"]:
        skipped += f"; lost {manifest['num_bytes_lost']} bytes in {manifest['num_damaged_regions']} damaged region(s)"
    print(
        f"{manifest['num_scenarios']} scenarios in {manifest['num_shards']} shards "
        f"({manifest['num_reused_shards']} already complete, {skipped}), "
        f"map spacing {manifest['map_spacing']:g} m, {manifest['seconds']:.1f} s -> {args.out}"
    )
    return 0
