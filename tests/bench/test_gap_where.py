"""``bench/gap_where.py``: a rollout's fate after its first stop, on hand-made speed and leader sequences."""

from __future__ import annotations

import torch
from bench_fixtures import load_bench


def _fate(speed: list[float], leader_gap: list[float | None], t: int, ok: list[bool] | None = None):
    gap_where = load_bench("gap_where")
    n = len(speed)
    has = torch.tensor([g is not None for g in leader_gap])
    gap = torch.tensor([g if g is not None else 0.0 for g in leader_gap])
    valid = torch.ones(n, dtype=torch.bool) if ok is None else torch.tensor(ok)
    return gap_where.after_first_stop(torch.tensor(speed), valid, has, gap, t)


def test_a_vehicle_that_drives_off_again_has_restarted():
    assert _fate([5.0, 0.2, 0.1, 1.0, 3.0], [None] * 5, t=1) == (True, None)


def test_a_vehicle_that_stands_for_good_says_how_often_the_way_ahead_was_free():
    # after the stop at step 1: a leader 3 m ahead on steps 2 and 3, none (or one 40 m away) on steps 4 and 5
    restarted, free = _fate([5.0, 0.2, 0.0, 0.0, 0.0, 0.0], [None, 2.0, 3.0, 3.0, None, 40.0], t=1)
    assert not restarted and free == 0.5
    # a fast step before the stop or at an invalid step does not count as driving again
    assert _fate([9.0, 0.2, 0.0, 6.0], [None] * 4, t=1, ok=[True, True, True, False]) == (False, 1.0)
    # nothing after the stop: no share
    assert _fate([5.0, 0.2], [None, None], t=1) == (False, None)
