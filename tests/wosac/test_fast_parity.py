"""Per-scenario parity of the fast engine with the official engine (2024 and 2025 configs).

Tolerances: meta-metric 1e-3, each likelihood 2e-3, minADE 1e-4 m; the rates must match exactly.
"""

from __future__ import annotations

import os

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

import math  # noqa: E402

import fast_fixtures as ff  # noqa: E402
import pytest  # noqa: E402
from scenario_builder import parity_scenario  # noqa: E402
from waymo_open_dataset.wdl_limited.sim_agents_metrics import metric_features, metrics  # noqa: E402

from niva.wosac.config import load_metrics_config  # noqa: E402
from niva.wosac.fast import METRIC_FIELDS, FastInputError, compare, score_scenarios  # noqa: E402

CONFIGS = ("2024", "2025")


def _cases():
    base = parity_scenario(0, n_agents=7)
    bare = parity_scenario(1, n_agents=6, lanes=False, signals=False, scenario_id="fast-no-lanes-no-signals")
    out = []
    for name, traj in (("constant-velocity-noisy", ff.constant_velocity(base, 4, noise=0.6, seed=1)),
                       ("log-replay", ff.log_replay(base, 4)),
                       ("bad", ff.bad_rollouts(base, 4, seed=2))):
        sc = type(base)()
        sc.CopyFrom(base)
        sc.scenario_id = f"fast-0-{name}"
        out.append((sc, ff.rollouts_from_array(sc, traj)))
    out.append((bare, ff.rollouts_from_array(bare, ff.constant_velocity(bare, 4, noise=0.3))))
    return out


@pytest.fixture(scope="module")
def scored():
    cases = _cases()
    official = {c: [] for c in CONFIGS}
    for sc, ro in cases:
        log_f, sim_f = metric_features.compute_scenario_rollouts_features(sc, ro, metrics._ChallengeType.SIM_AGENTS)
        for c in CONFIGS:
            m = metrics.compute_scenario_metrics_for_features_bundle(load_metrics_config(c), sc.scenario_id,
                                                                     log_f, sim_f)
            official[c].append({"scenario_id": m.scenario_id, **{f: float(getattr(m, f)) for f in METRIC_FIELDS}})
    fast = {c: score_scenarios([s for s, _ in cases], [r for _, r in cases], c) for c in CONFIGS}
    return cases, official, fast


@pytest.mark.parametrize("config", CONFIGS)
def test_every_field_matches_official(scored, config):
    _, official, fast = scored
    report = compare(official[config], fast[config])
    assert report["n_scenarios"] == 4 and not report["missing_in_fast"]
    for field, v in report["fields"].items():
        assert v["ok"], f"{config} {field}: |official - fast| = {v['max_abs_diff']:.2e} at {v['scenario_id']}"
    for off, fst in zip(official[config], fast[config]):
        assert set(fst) == set(off)  # exactly the official dict
        for rate in ("simulated_collision_rate", "simulated_offroad_rate", "simulated_traffic_light_violation_rate"):
            assert math.isclose(off[rate], fst[rate], abs_tol=1e-6), (off["scenario_id"], rate)


def test_cases_exercise_the_metric(scored):
    """The parity is only evidence if the cases produce collisions, offroad and red-light events."""
    _, official, _ = scored
    bad = next(r for r in official["2025"] if r["scenario_id"] == "fast-0-bad")
    assert bad["simulated_collision_rate"] > 0 and bad["simulated_offroad_rate"] > 0
    assert bad["simulated_traffic_light_violation_rate"] > 0 and bad["traffic_light_violation_likelihood"] < 0.99
    bare = next(r for r in official["2025"] if r["scenario_id"] == "fast-no-lanes-no-signals")
    assert bare["simulated_traffic_light_violation_rate"] == 0.0
    metas = [r["metametric"] for r in official["2024"]]
    assert max(metas) - min(metas) > 0.1


def test_batching_does_not_change_results(scored):
    cases, _, fast = scored
    for (sc, ro), joint in zip(cases, fast["2025"]):
        alone = score_scenarios([sc], [ro], "2025")[0]
        for f in METRIC_FIELDS:
            assert alone[f] == pytest.approx(joint[f], abs=1e-6, nan_ok=True), f


def test_scenario_without_road_edges_is_unscorable_in_both_engines():
    sc = parity_scenario(2, n_agents=4, road_edges=False, scenario_id="fast-no-road-edges")
    ro = ff.rollouts_from_array(sc, ff.constant_velocity(sc, 2))
    with pytest.raises(ValueError, match="road edges"):
        metrics.compute_scenario_metrics_for_bundle(load_metrics_config("2024"), sc, ro)
    with pytest.raises(FastInputError, match="no road edges"):
        score_scenarios([sc], [ro], "2024")
    seen = []
    assert score_scenarios([sc], [ro], "2024", on_error=lambda sid, exc: seen.append(sid)) == []
    assert seen == ["fast-no-road-edges"]


def test_compare_flags_a_difference():
    row = {"scenario_id": "a", "metametric": 0.5, "linear_speed_likelihood": 0.4}
    worse = dict(row, metametric=0.502)
    report = compare([row], [worse])
    assert not report["ok"] and not report["fields"]["metametric"]["ok"]
    assert report["fields"]["linear_speed_likelihood"]["ok"]
    assert compare([row], [dict(row)])["ok"]


def test_array_rollouts_score_like_protos(scored):
    """``niva.sim.Rollouts``-style arrays (object_id + trajectory) are accepted and give the same rows."""
    from types import SimpleNamespace

    import numpy as np

    cases, _, fast = scored
    sc, ro = cases[2]
    ids = [t.object_id for t in ro.joint_scenes[0].simulated_trajectories][::-1]  # any order
    by_id = [{t.object_id: t for t in scene.simulated_trajectories} for scene in ro.joint_scenes]
    traj = np.array([[[by_id[r][i].center_x, by_id[r][i].center_y, by_id[r][i].center_z, by_id[r][i].heading]
                      for i in ids] for r in range(len(ro.joint_scenes))], np.float32).transpose(0, 1, 3, 2)
    arrays = SimpleNamespace(scenario_id=sc.scenario_id, object_id=np.array(ids), trajectory=traj)
    row = score_scenarios([sc], [arrays], "2025")[0]
    for f in METRIC_FIELDS:
        assert row[f] == pytest.approx(fast["2025"][2][f], abs=1e-6, nan_ok=True), f


@pytest.mark.skipif(not __import__("torch").cuda.is_available(), reason="no CUDA device here")
def test_cuda_matches_cpu(scored):
    cases, _, fast = scored
    rows = score_scenarios([s for s, _ in cases], [r for _, r in cases], "2025", device="cuda")
    assert compare(fast["2025"], rows)["ok"]
