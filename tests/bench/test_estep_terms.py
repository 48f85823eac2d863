"""``bench/estep_terms.py``: each E-step term's argmax read against the truth and the lane-graph label."""

from __future__ import annotations

import numpy as np
import pytest
from bench_fixtures import load_bench

from niva.data.lane_graph import MANOEUVRES


def test_readings_score_each_term_and_sum_against_truth_and_label():
    estep_terms = load_bench("estep_terms")
    rng = np.random.default_rng(0)
    label = np.array([0, 1, 2, 5, -1, 1, 2, 0])
    true = np.array([MANOEUVRES[i] if i >= 0 else "turn_left" for i in label])
    K = 6
    prior = np.full((len(label), K), -5.0)
    prior[np.arange(len(label)), np.where(label >= 0, label, 0)] = 0.0  # the prior names every manoeuvre
    terms = {"likelihood": rng.normal(0, 50, (len(label), K)), "goal": np.zeros((len(label), K)), "prior": prior}
    res = estep_terms.readings(terms, true, label, np.full(len(label), 80))
    assert res["prior"]["accuracy_label"] == 1.0 and res["prior"]["accuracy_truth"] == 1.0
    assert res["prior"]["nmi_truth"] == pytest.approx(1.0)
    assert res["goal + prior"]["codes"] == res["prior"]["codes"]  # a flat goal changes nothing
    # the summed likelihood (tens of nats of noise here) drowns the prior; divided by the steps it does not
    assert res["likelihood / steps + goal + prior"]["accuracy_label"] == 1.0
    assert res["likelihood + goal + prior"]["accuracy_label"] < 1.0
