"""``niva control-study`` (``make control-study``): intention and style control of NIVA measured against the
synthetic world's ground truth -> ``OUT/control.json``, ``OUT/table.md``, figures. See
``niva.jobs.control_study`` for the stages (each cached under ``OUT/cache/``: a rerun resumes) and README
"Controllability study" for what each number means.

Examples::

    niva control-study                                  # the full study (reports/control), default checkpoint
    niva control-study --quick --out reports/control-quick      # a smoke run: 8 scenarios, few rollouts
    niva control-study --max-scenarios 16 --rollouts 2  # sizes one by one
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from niva.cli.argtypes import bootstrap_count, non_negative, positive

if TYPE_CHECKING:
    from niva.jobs.control_study import StudySettings


def _styles(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(s) for s in text.split(",") if s.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"--styles takes comma-separated numbers, got {text!r}") from None
    if len(values) < 2 or list(values) != sorted(set(values)):
        raise argparse.ArgumentTypeError(f"--styles needs at least 2 increasing distinct values, got {text!r}")
    return values


STAGES = ("intention", "style", "forced", "sweep", "realism")


def _stages(text: str) -> tuple[str, ...]:
    names = tuple(s.strip() for s in text.split(",") if s.strip())
    bad = [s for s in names if s not in STAGES]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"--stages: choose from {', '.join(STAGES)}, got {text!r}")
    return names


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from niva.jobs.control_study import DEFAULT_DATA, DEFAULT_OUT

    parser.add_argument("--data", default=str(DEFAULT_DATA),
                        help="synthetic data set with training/, validation/ and latents/ (default data/synth)")
    parser.add_argument("--checkpoint", default=None, help="NIVA checkpoint (default: the shipped one)")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="output folder (default reports/control)")
    parser.add_argument("--max-scenarios", type=positive, default=None,
                        help="validation scenarios (default: all; --quick: 8)")
    parser.add_argument("--train-scenarios", type=positive, default=None,
                        help="training scenarios for the fits (default 1000: all of the synthetic split; --quick: 48)")
    parser.add_argument("--rollouts", type=positive, default=None,
                        help="rollouts per forced intention and per style value (default 4; --quick: 2)")
    parser.add_argument("--realism-rollouts", type=positive, default=None,
                        help="rollouts for the realism comparison (default 32, WOSAC's count; --quick: 8)")
    parser.add_argument("--styles", type=_styles, default=(-2.0, -1.0, 0.0, 1.0, 2.0),
                        help="style values s of the sweep (default -2,-1,0,1,2)")
    parser.add_argument("--sweep-direction", choices=("true_style", "speed"), default="true_style",
                        help="which training-split direction w the sweep moves along (default true_style)")
    parser.add_argument("--stages", type=_stages, default=STAGES,
                        help=f"comma-separated subset of {','.join(STAGES)} (default: all)")
    parser.add_argument("--min-future-steps", type=non_negative, default=40,
                        help="logged future steps an agent needs to be studied (default 40)")
    parser.add_argument("--bootstrap", type=bootstrap_count, default=None, help="bootstrap resamples (default 1000)")
    parser.add_argument("--seed", type=int, default=0, help="rollout, k-means and bootstrap seed")
    parser.add_argument("--batch-size", type=positive, default=8, help="scenarios per model call")
    parser.add_argument("--examples", type=non_negative, default=3, help="agents in the forced-intention figure")
    parser.add_argument("--config", default="2024", help="WOSAC metric config (2024 | 2025 | path)")
    parser.add_argument("--device", default="cpu", help="cpu | cuda | auto")
    parser.add_argument("--threads", type=positive, default=1,
                        help="torch threads (default 1: more oversubscribe a shared 2-core box)")
    parser.add_argument("--quick", action="store_true",
                        help="a smoke run (8 validation / 48 training scenarios, 2 and 8 rollouts, 200 resamples); "
                             "explicit options win")
    parser.add_argument("--fresh", action="store_true", help="ignore the cached stages and redo everything")
    parser.add_argument("--skip-corrupt", action="store_true", help="skip corrupt records / invalid scenarios")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def settings_from_args(args: argparse.Namespace) -> "StudySettings":
    """The study's settings: the sizes given, else ``--quick``'s, else the study's defaults."""
    from niva.jobs.control_study import QUICK, StudySettings

    sizes = {"max_scenarios": args.max_scenarios, "train_scenarios": args.train_scenarios,
             "rollouts": args.rollouts, "realism_rollouts": args.realism_rollouts, "bootstrap": args.bootstrap}
    defaults = StudySettings()
    for name, value in sizes.items():
        if value is None:
            sizes[name] = QUICK[name] if args.quick else getattr(defaults, name)
    return StudySettings(data=str(args.data), checkpoint=args.checkpoint, out=str(args.out), styles=args.styles,
                         sweep_direction=args.sweep_direction, seed=args.seed, batch_size=args.batch_size,
                         min_future_steps=args.min_future_steps, config=args.config, device=args.device,
                         examples=args.examples, skip_corrupt=args.skip_corrupt, fresh=args.fresh,
                         progress=not args.no_progress, stages=tuple(args.stages), **sizes)


def run(args: argparse.Namespace) -> int:
    import torch

    from niva.jobs.control_study import run_study

    torch.set_num_threads(args.threads)
    settings = settings_from_args(args)
    doc = run_study(settings)
    out = Path(settings.out)
    print((out / "table.md").read_text())
    missed = [k for k, t in doc.get("targets", {}).items() if t.get("met") is False]
    print(f"control-study done in {doc['seconds']['total']:.0f} s: {out}/control.json, table.md, "
          f"{', '.join(p.name for p in sorted(out.glob('*.png')))}"
          + (f"; targets missed: {', '.join(missed)}" if missed else ""), file=sys.stderr)
    return 0
