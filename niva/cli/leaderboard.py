"""``niva leaderboard``: tables of our scoring runs, then the paper's published rows under their own heading."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--runs", nargs="+", default=["reports/eval-val"],
                        help="run folders (with metrics.json) or folders of runs (default: reports/eval-val)")
    parser.add_argument("--out", type=Path, default=Path("reports/leaderboard"),
                        help="output prefix: writes PREFIX.md, PREFIX.tex, PREFIX.csv (default reports/leaderboard)")


def run(args: argparse.Namespace) -> int:
    from niva.wosac.leaderboard import write_leaderboard

    try:
        paths = write_leaderboard(args.runs, args.out)
    except (FileNotFoundError, ValueError) as exc:
        print(f"niva leaderboard: {exc}", file=sys.stderr)
        return 2
    print(paths["md"].read_text())
    print("wrote " + ", ".join(str(p) for p in paths.values()))
    return 0
