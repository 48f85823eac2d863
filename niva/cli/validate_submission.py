"""``niva validate-submission ARCHIVE --data TEST_GLOB``: every problem of a submission archive, before upload."""

from __future__ import annotations

import argparse

from niva.cli.argtypes import positive
from niva.cli.options import comma_list


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("archive", help="the submission .tar.gz")
    parser.add_argument("--data", default=None, help="the test split's Scenario shards (glob / dir / list)")
    parser.add_argument("--allow-placeholders", action="store_true",
                        help="CHANGE-ME metadata only warns (a dry run that will not be uploaded)")
    parser.add_argument("--max-per-kind", type=positive, default=10, help="problems listed per kind")
    parser.add_argument("--quiet", action="store_true")


def run(args: argparse.Namespace) -> int:
    from niva.wosac.validate import validate_archive

    data = comma_list(args.data) if args.data else None
    report = validate_archive(args.archive, data, allow_placeholders=args.allow_placeholders,
                              progress=not args.quiet)
    print(report.format(max_per_kind=args.max_per_kind))
    return 0 if report.ok else 1
