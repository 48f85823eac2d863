"""``niva plot``: one PNG per scenario with the map, history, the rollouts of every sim agent and the logged future;
``--control``: one agent's rollouts over intentions x styles (``niva.sim.control_plot``); ``--control --study``:
the figures of a control-study folder again."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from niva.cli.argtypes import positive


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
    _add_control_arguments(parser)
    parser.add_argument("--study", type=Path, default=None,
                        help="with --control: redraw the figures of a `niva control-study` folder (e.g. "
                             "reports/control) instead of the grid; needs no --data / --checkpoint")


def _add_control_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of the control grid."""
    g = parser.add_argument_group("control grid (--control; needs --checkpoint, not --rollouts)")
    g.add_argument("--control", action="store_true", help="plot a grid of one agent's rollouts: intentions x styles")
    g.add_argument("--checkpoint", default=None, help="NIVA checkpoint (default: the `make train` one)")
    g.add_argument("--agent", type=int, default=None, help="object id of the agent to control (default: the "
                   "evaluated vehicle that travels farthest)")
    g.add_argument("--styles", default="-2,0,2", help="aggressiveness values (prior std) for the rows")
    g.add_argument("--control-rollouts", type=positive, default=8, help="rollouts per cell")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--style-data", default="data/synth",
                   help="data set whose training split fits the aggressiveness direction when none is saved")


def _run_control(args: argparse.Namespace) -> int:
    """``niva plot --control``: one PNG per chosen scenario under ``--out``, printed as each is written."""
    from niva.sim.control_plot import control_plots

    try:
        styles = [float(s) for s in str(args.styles).split(",") if s.strip()]
        for path in control_plots(args.data, args.out, styles, checkpoint=args.checkpoint, scenarios=args.scenarios,
                                  agent=args.agent, num_rollouts=args.control_rollouts, seed=args.seed,
                                  style_data=args.style_data):
            print(path)
    except (FileNotFoundError, KeyError, ValueError) as exc:
        print(f"niva plot --control: {exc}", file=sys.stderr)
        return 2
    return 0


def run(args: argparse.Namespace) -> int:
    if args.control and args.study is not None:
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
    if args.control:
        return _run_control(args)
    if args.rollouts is None:
        print("niva plot: --rollouts is required (or --control with --checkpoint)", file=sys.stderr)
        return 2
    from niva.jobs.plot import plot

    try:
        paths = plot(args.data, args.rollouts, args.out, scenarios=args.scenarios, max_plots=args.max,
                     metrics=args.metrics)
    except (FileNotFoundError, KeyError, ValueError) as exc:
        print(f"niva plot: error: {exc}", file=sys.stderr)
        return 2
    for p in paths:
        print(p)
    if not paths:
        print("niva plot: no scenario of the data has a rollout file", file=sys.stderr)
        return 1
    return 0
