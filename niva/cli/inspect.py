"""``niva inspect``: one line per scenario of WOMD Scenario TFRecord files (the first look at a data file).

Prints scenario id, number of tracks / sim agents / evaluation agents, current time index, number of steps,
map feature counts per type, number of dynamic map states and the map's bounding box. ``--json`` prints one JSON
object per scenario per line (JSON Lines, the records of :func:`niva.jobs.inspect.summarize`), for scripts and bug
reports.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from niva.cli.argtypes import positive

# Short column names for the human table, in MapType order (without UNSET, which gets its own column if present).
_MAP_COLUMNS = [("lane", "lane"), ("road_line", "line"), ("road_edge", "edge"), ("stop_sign", "stop"),
                ("crosswalk", "xwalk"), ("speed_bump", "bump"), ("driveway", "drive")]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("paths", nargs="+", metavar="PATH", help="Scenario TFRecord files, globs or directories")
    parser.add_argument("--json", action="store_true", help="one JSON object per scenario per line")
    parser.add_argument("--skip-corrupt", action="store_true", help="log and skip corrupt records / invalid scenarios")
    parser.add_argument("--max-scenarios", type=positive, default=None, metavar="N", help="stop after N scenarios")


def _header() -> str:
    cols = ["tracks", "sim", "eval", "now", "steps"] + [c for _, c in _MAP_COLUMNS] + ["dyn", "map bbox (x0 y0 x1 y1)"]
    return f"{'scenario_id':<18}" + "".join(f"{c:>7}" for c in cols[:-1]) + "  " + cols[-1]


def _row(rec: dict[str, Any]) -> str:
    m = rec["map_features"]
    values = [rec["num_tracks"], rec["num_sim_agents"], rec["num_eval_agents"], rec["current_time_index"],
              rec["num_steps"]] + [m[k] for k, _ in _MAP_COLUMNS] + [rec["num_dynamic_map_states"]]
    bbox = "-" if rec["map_bbox"] is None else " ".join(f"{v:.1f}" for v in rec["map_bbox"])
    extra = f"  ({m['unset']} features without data)" if m.get("unset") else ""
    return f"{rec['scenario_id']:<18}" + "".join(f"{v:>7}" for v in values) + "  " + bbox + extra


def run(args: argparse.Namespace) -> int:
    from niva.data.tfrecord import SkipTally
    from niva.data.womd import expand_paths
    from niva.jobs.inspect import scenario_summaries

    # A missing path or a corrupt record (without --skip-corrupt) propagates: the CLI prints it on one line, exit 2.
    paths = expand_paths(args.paths)
    out = sys.stdout
    total = 0
    skipped = SkipTally()
    for path in paths:
        if not args.json:
            print(f"== {path}", file=out)
            print(_header(), file=out)
        count = 0
        skipped_before = len(skipped.messages)
        for rec in scenario_summaries(path, skip_corrupt=args.skip_corrupt, on_skip=skipped):
            print(json.dumps(rec) if args.json else _row(rec), file=out, flush=args.json)
            count += 1
            total += 1
            if args.max_scenarios is not None and total >= args.max_scenarios:
                break
        if not args.json:
            empty = count == 0 and len(skipped.messages) == skipped_before
            print(f"-- {count} scenario{'s' if count != 1 else ''}" + (" (empty file)" if empty else ""), file=out)
        if args.max_scenarios is not None and total >= args.max_scenarios:
            break
    if skipped.count:
        print(f"niva inspect: {skipped.describe()}", file=sys.stderr)
    if not args.json:
        print(f"{total} scenarios in {len(paths)} file(s)", file=out)
    return 0
