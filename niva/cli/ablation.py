"""``niva ablation SPEC``: run (or resume) one ablation job and write its tables.

Examples::

    niva ablation bench/ablations/neighbors.yaml                 # quick profile, resumes finished cells
    niva ablation bench/ablations/blocks.yaml --profile standard # converged CPU models, 64 scenarios, 2 seeds
    niva ablation bench/ablations/blocks.yaml --profile paper    # WOMD=/data/womd, paper training settings
    niva ablation bench/ablations/data_ratio.yaml --seeds 0,1,2  # intervals over scenarios and three seeds
    niva ablation bench/ablations/neighbors.yaml --list          # which cells are finished
    niva ablation bench/ablations/neighbors.yaml --report-only   # rebuild the tables from finished cells
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from niva.cli.options import add_executor_arguments, executor_from_args


def _seeds(text: str) -> list[int]:
    try:
        seeds = [int(s) for s in text.replace(" ", "").split(",") if s]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--seeds takes comma-separated integers, got {text!r}") from None
    if not seeds or any(s < 0 for s in seeds):
        raise argparse.ArgumentTypeError(f"--seeds takes non-negative integers, got {text!r}")
    return seeds


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("spec", help="job spec, e.g. bench/ablations/neighbors.yaml")
    parser.add_argument("--profile", default="quick",
                        help="profile of the spec (quick | standard | paper; default quick)")
    parser.add_argument("--force", action="store_true", help="recompute every cell (and retrain its models)")
    parser.add_argument("--seeds", type=_seeds, default=None, help="comma-separated seeds, replacing the spec's")
    parser.add_argument("--out", default=None, help="output folder (default reports/ablations/<job>)")
    parser.add_argument("--womd", default=None, metavar="DIR",
                        help="a WOMD download for the paper profile (sets ${WOMD} of the spec; default: $WOMD)")
    parser.add_argument("--list", action="store_true", help="print the cells and whether each is finished; run nothing")
    parser.add_argument("--report-only", action="store_true",
                        help="rebuild results.csv / tables / plot / provenance from the finished cells only")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    add_executor_arguments(parser)  # the cells' rollouts and scoring (training stays local / torchrun)


def run(args: argparse.Namespace) -> int:
    from niva.jobs.ablation import finished_cells, run_job
    from niva.jobs.ablation_spec import SpecError, load_spec

    if args.womd:
        os.environ["WOMD"] = args.womd
    try:
        spec = load_spec(args.spec, profile=args.profile, seeds=args.seeds)
    except SpecError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else Path("reports") / "ablations" / spec.name

    if args.list or args.report_only:
        rows = list(finished_cells(spec, out))
        if args.list:
            for cell, record in rows:
                state = "missing" if record is None else record["status"]
                print(f"{state:>14}  {cell.key}")
            print(f"{sum(r is not None for _, r in rows)} of {len(rows)} cells finished in {out}/cells")
            return 0
        done = [r for _, r in rows if r is not None]
        if not done:
            print(f"niva ablation: error: no finished cells in {out}/cells to report on (run the job first)",
                  file=sys.stderr)
            return 2
        from niva.jobs.ablation import JobResult
        from niva.jobs.ablation_report import write_reports

        result = JobResult(spec=spec, out_dir=out, cells=done, computed=[], reused=[r["cell_key"] for r in done],
                           data=None, wall_s=0.0)
        paths = write_reports(result)
        print(f"rebuilt from {len(done)} of {len(rows)} cells: " + ", ".join(str(p) for p in paths.values()))
        return 0

    from niva.executor import ExecutorLost
    from niva.jobs.ablation_stages import RealStages

    executor = executor_from_args(args)
    try:
        with executor:
            result = run_job(spec, out, stages=RealStages(executor=executor), force=args.force,
                             progress=not args.quiet)
    except ExecutorLost as exc:
        print(f"niva ablation: {exc}", file=sys.stderr)
        return 3
    print(f"{spec.name} ({spec.profile}): {len(result.computed)} cells computed, {len(result.reused)} reused, "
          f"{result.wall_s:.1f} s")
    print((out / "table.md").read_text())
    print(f"reports in {out}/ (results.csv, scenarios.csv, curves.csv, table.md, table.tex, table.csv, "
          f"{spec.name}.png, {spec.name}_curves.png where models validated, provenance.json)")
    return 0
