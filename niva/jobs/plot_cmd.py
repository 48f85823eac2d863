"""``niva plot``: one PNG per scenario with the map, history, the rollouts of every sim agent and the logged future."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from niva.argtypes import positive


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", default=None,
                        help="scenario TFRecords (glob, file or folder; required unless --control --study)")
    parser.add_argument("--rollouts", type=Path, default=None,
                        help="folder of <scenario_id>.binproto rollouts (required unless --control)")
    parser.add_argument("--out", type=Path, default=None,
                        help="folder for the PNGs (required unless --control --study: default the study folder)")
    parser.add_argument("--scenarios", nargs="+", default=None, help="scenario ids to plot (default: the first --max)")
    parser.add_argument("--max", type=positive, default=4, help="how many scenarios without --scenarios (default 4)")
    parser.add_argument("--metrics", type=Path, default=None,
                        help="a run's scenario_metrics.csv/parquet, to print each scenario's scores in its title")
    from niva.sim.control_plot import add_control_arguments  # --control grid (sampler engineer's hook)

    add_control_arguments(parser)
    parser.add_argument("--study", type=Path, default=None,
                        help="with --control: redraw the figures of a `niva control-study` folder (e.g. "
                             "reports/control) instead of the grid; needs no --data / --checkpoint")


def _metrics_by_id(path: Path | None) -> dict:
    if path is None:
        return {}
    import pandas as pd

    df = pd.read_parquet(path) if path.suffix == ".parquet" else pd.read_csv(path)
    return {str(r["scenario_id"]): r for r in df.to_dict("records")}


def run(args: argparse.Namespace) -> int:
    if getattr(args, "control", False) and args.study is not None:
        from niva.jobs.control_study_plot import plot_study

        paths = plot_study(args.study, args.out)
        for p in paths.values():
            print(p)
        if not paths:
            print(f"niva plot: {args.study} has no figure data yet (run `niva control-study`)", file=sys.stderr)
            return 1
        return 0
    if args.study is not None:
        print("niva plot: --study goes with --control", file=sys.stderr)
        return 2
    if args.data is None or args.out is None:
        print("niva plot: --data and --out are required (or --control --study DIR)", file=sys.stderr)
        return 2
    if getattr(args, "control", False):
        from niva.sim.control_plot import run_control

        return run_control(args)
    if args.rollouts is None:
        print("niva plot: --rollouts is required (or --control with --checkpoint)", file=sys.stderr)
        return 2
    from niva.wosac.plot import plot_dataset

    try:
        paths = plot_dataset(args.data, args.rollouts, args.out, scenario_ids=args.scenarios, max_plots=args.max,
                             metrics_by_id=_metrics_by_id(args.metrics))
    except (FileNotFoundError, KeyError, ValueError) as exc:
        print(f"niva plot: error: {exc}", file=sys.stderr)
        return 2
    for p in paths:
        print(p)
    if not paths:
        print("niva plot: no scenario of the data has a rollout file", file=sys.stderr)
        return 1
    return 0
