"""What the bench where-scripts (``offroad_where``, ``gap_where``, ``ade_where``) share: their command line (a
rollout folder, the data it was made from, how many scenarios) and one fast-engine batch per scenario.

Why one place: the three read a rollout folder against its log the same way, and a fourth should not copy it.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Callable, Iterator

ROOT = Path(__file__).resolve().parents[1]


def parse_where_args(doc: str, add: Callable[[argparse.ArgumentParser], None] | None = None) -> argparse.Namespace:
    """``rollouts`` (folder of ``<scenario_id>.binproto``), ``--data``, ``--max``, plus what ``add`` adds; one
    PyTorch thread (these run beside jobs on a shared box)."""
    import torch

    ap = argparse.ArgumentParser(description=doc.split("\n")[0])
    ap.add_argument("rollouts", type=Path, help="folder of <scenario_id>.binproto")
    ap.add_argument("--data", default=str(ROOT / "data/synth/validation/*.tfrecord-*"))
    ap.add_argument("--max", type=int, default=64, help="scenarios")
    if add is not None:
        add(ap)
    torch.set_num_threads(1)
    return ap.parse_args()


def scenario_batches(args: argparse.Namespace) -> Iterator[tuple]:
    """``(Scenario, PreparedScenario, fast-engine Batch of that one scenario)`` for every scenario of ``--data``
    with a file in the rollout folder (``niva.wosac.rollout_folder.logged_with_rollouts``), at most ``--max``."""
    from niva.wosac.fast.batch import collate
    from niva.wosac.fast.prepare import prepare
    from niva.wosac.rollout_folder import logged_with_rollouts

    for scenario, scenario_rollouts in logged_with_rollouts(args.data, args.rollouts, args.max):
        prepared = prepare(scenario, scenario_rollouts)
        yield scenario, prepared, collate([prepared])
