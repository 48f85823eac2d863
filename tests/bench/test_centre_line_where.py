"""``bench/centre_line_where.py``: a path that crosses a centre line is counted, one that touches or runs beside it
is not."""

from __future__ import annotations

import numpy as np
from bench_fixtures import load_bench


def test_crossing_a_line_is_counted_and_running_beside_it_or_past_its_end_is_not():
    cl = load_bench("centre_line_where")
    line = np.array([[[0.0, 0.0], [50.0, 0.0]]])  # y = 0 from x = 0 to 50
    x = np.linspace(0.0, 40.0, 20)  # no vertex exactly on the line (a proper crossing is counted)
    across = np.stack([x, 2.0 - 0.1 * x], -1)  # from y = 2 to y = -2
    beside = np.stack([x, np.full_like(x, 1.5)], -1)
    past_end = np.stack([np.full_like(x, 55.0), 2.0 - 0.1 * x], -1)  # crosses y = 0 beyond the line's end
    paths = np.stack([across, beside, past_end])
    assert cl.crosses(paths, line).tolist() == [True, False, False]
    assert cl.crosses(paths, np.zeros((0, 2, 2))).tolist() == [False, False, False]


def test_centre_lines_are_the_solid_yellow_road_lines_of_the_map():
    from scenario_builder import full_scenario

    from niva.data.scenario import scenario_from_proto

    cl = load_bench("centre_line_where")
    segs = cl.centre_lines(scenario_from_proto(full_scenario()).map)  # its one solid double yellow: 20 m at y = 1.75
    assert segs.shape[1:] == (2, 2)
    assert np.isclose(np.linalg.norm(segs[:, 1] - segs[:, 0], axis=-1).sum(), 20.0, atol=1e-3)
    assert np.allclose(segs[..., 1], 1.75)
