"""The controllability study (`niva control-study`): its statistics, the lane-graph manoeuvre classifier on a
hand-made junction, forced latents reaching the sampler, and the whole study on a tiny generated split."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from sampler_fixtures import one_thread, scenarios, tiny_model  # noqa: F401  (one_thread: autouse fixture)

from niva.data.lane_graph import LaneGraph, end_speed
from niva.data.scenario import MapPolylines, MapType, Ragged
from niva.sim.control_stats import (
    cluster_bootstrap,
    contingency,
    majority_mapping,
    monotone,
    nmi,
    ridge_direction,
    slopes,
    spearman,
)

# ================================================================================================ statistics


def test_nmi_of_a_perfect_assignment_is_one_and_of_a_random_one_near_zero():
    rng = np.random.default_rng(0)
    truth = rng.choice(["turn_left", "straight", "turn_right", "stop"], 4000)
    perm = {"turn_left": 3, "straight": 0, "turn_right": 5, "stop": 1}
    assert nmi([perm[t] for t in truth], truth) == pytest.approx(1.0)
    assert nmi(truth, truth) == pytest.approx(1.0)
    random = rng.integers(0, 6, len(truth))
    assert nmi(random, truth) < 0.01
    from sklearn.metrics import normalized_mutual_info_score

    half = np.where(rng.random(len(truth)) < 0.5, [perm[t] for t in truth], random)
    assert nmi(half, truth) == pytest.approx(normalized_mutual_info_score(truth, half), abs=1e-9)


def test_small_statistics():
    table, rows, cols = contingency([0, 0, 1], ["a", "b", "b"], [0, 1, 2], ["a", "b"])
    assert table.tolist() == [[1, 1], [0, 1], [0, 0]] and rows == [0, 1, 2] and cols == ["a", "b"]
    assert majority_mapping([0, 0, 0, 2], ["x", "y", "y", "z"], 3) == ["y", None, "z"]
    assert monotone(np.array([[1, 2, 3], [1, 1, 2], [3, 2, 1], [1, np.nan, 3]])).tolist() == [True, False, False, False]
    assert monotone(np.array([[3, 2, 1]]), increasing=False).tolist() == [True]
    assert slopes(np.array([[0.0, 2.0, 4.0]]), [-1, 0, 1])[0] == pytest.approx(2.0)
    assert spearman([1, 2, 3, 4], [10, 20, 30, 40]) == pytest.approx(1.0)
    x = np.random.default_rng(1).normal(size=(200, 4))
    w = ridge_direction(x, x @ np.array([0.0, 3.0, 0.0, -4.0]), ridge=1e-6)
    assert np.allclose(w, [0.0, 0.6, 0.0, -0.8], atol=1e-3)
    groups = np.repeat(np.arange(20), 5)
    values = np.arange(100.0)
    ci = cluster_bootstrap(lambda idx: float(values[idx].mean()), groups, 200, seed=0)
    assert ci[0] < values.mean() < ci[1]
    assert ci == cluster_bootstrap(lambda idx: float(values[idx].mean()), groups, 200, seed=0)


def _agent_table(style, summary):
    """An :class:`AgentTable` of ``len(style)`` vehicles, one per scenario, with these true styles and summaries."""
    import dataclasses

    from niva.sim.control_study import AgentTable

    n = len(style)
    fill = {"scenario_id": np.array([f"s{i}" for i in range(n)]), "true_style": np.asarray(style, float),
            "log_summary": np.asarray(summary, float), "agent_type": np.ones(n, np.int64),
            "true_intention": np.full(n, "straight"), "log_label": np.full(n, "straight"),
            "style_mean": np.zeros((n, 4), np.float32), "intention_probs": np.full((n, 3), 1 / 3, np.float32),
            "end_local": np.zeros((n, 2)), "feasible": np.ones((n, 6), bool)}
    return AgentTable(**{f.name: fill.get(f.name, np.zeros(n)) for f in dataclasses.fields(AgentTable)})


def test_the_supervised_style_reference_reads_what_the_log_reveals():
    from niva.sim.control_measures import MIN_REFERENCE_AGENTS, style_measures, supervised_style_prediction
    from niva.sim.control_study import SUMMARY_FEATURES

    rng = np.random.default_rng(0)

    def tables(informative: bool):
        out = []
        for n in (600, 300):
            style = rng.normal(size=n)
            summary = rng.normal(size=(n, len(SUMMARY_FEATURES)))
            if informative:  # the p95 acceleration carries the style (as the synthetic world's max_accel does)
                summary[:, SUMMARY_FEATURES.index("p95_accel")] = np.exp(0.25 * style) + 0.02 * rng.normal(size=n)
            out.append(_agent_table(style, summary))
        return out

    fit = {"direction_true_style": None, "direction_speed": None}
    for informative, lo, hi in ((True, 0.9, 1.0), (False, -0.2, 0.2)):
        train, val = tables(informative)
        pred = supervised_style_prediction(train, val)
        ref = style_measures(val, fit, 100, 0, pred)["reference_supervised"]
        assert lo <= ref["value"] <= hi, (informative, ref["value"])
        assert ref["n"] == len(val)
    few = train.subset(np.arange(MIN_REFERENCE_AGENTS - 1))
    assert supervised_style_prediction(few, val) is None  # too few training agents with a true style: no reference


def test_the_trajectory_summary_of_a_hand_made_drive():
    from types import SimpleNamespace

    from niva.sim.control_study import SUMMARY_FEATURES, trajectory_summary

    T = 41
    t = np.arange(T) * 0.1
    speed = 2.0 * t  # 2 m/s^2 from standstill, heading east
    x = np.stack([t * t, t * t + 1.0])  # a second agent 1 m ahead and 1 m to the left, the same motion
    y = np.stack([np.zeros(T), np.ones(T)])
    tracks = SimpleNamespace(valid=np.ones((2, T), bool), vx=np.stack([speed, speed]), vy=np.zeros((2, T)),
                             heading=np.zeros((2, T)), x=x, y=y, num_tracks=2)
    got = dict(zip(SUMMARY_FEATURES, trajectory_summary(SimpleNamespace(tracks=tracks), 0)))
    assert got["p95_accel"] == pytest.approx(2.0) and got["p5_accel"] == pytest.approx(2.0)
    assert got["mean_abs_accel"] == pytest.approx(2.0) and got["max_abs_yaw_rate"] == 0.0
    assert got["mean_speed"] == pytest.approx(4.0) and got["max_speed"] == pytest.approx(8.0)
    assert got["stopped_fraction"] == pytest.approx(3 / T)  # 0, 0.2 and 0.4 m/s are below 0.5
    assert got["median_nearest_m"] == pytest.approx(math.sqrt(2.0))
    alone = SimpleNamespace(tracks=SimpleNamespace(**{**vars(tracks), "valid": np.array([[True] * T, [False] * T])}))
    assert dict(zip(SUMMARY_FEATURES, trajectory_summary(alone, 0)))["p10_nearest_m"] == 100.0  # nobody near


# ================================================================================================ lane graph


def _line(a, b, step=0.5):
    a, b = np.asarray(a, float), np.asarray(b, float)
    n = max(2, int(np.hypot(*(b - a)) / step) + 1)
    return np.linspace(a, b, n)


def _arc(centre, radius, a0, a1, n=40):
    t = np.linspace(a0, a1, n)
    return np.stack([centre[0] + radius * np.cos(t), centre[1] + radius * np.sin(t)], -1)


def junction_map() -> MapPolylines:
    """Three parallel eastbound lanes (1 in the middle, 2 on its left, 3 on its right) ending at x = 0; from lane 1
    a left, a straight and a right connector (11, 12, 13) to exit lanes 21 (north), 22 (east), 23 (south)."""
    lanes = {
        1: (_line((-80, 0), (0, 0)), False, [], [11, 12, 13], [2], [3]),
        2: (_line((-80, 3.5), (0, 3.5)), False, [], [], [], [1]),
        3: (_line((-80, -3.5), (0, -3.5)), False, [], [], [1], []),
        11: (_arc((0, 10), 10, -math.pi / 2, 0), True, [1], [21], [], []),
        12: (_line((0, 0), (20, 0)), True, [1], [22], [], []),
        13: (_arc((0, -10), 10, math.pi / 2, 0), True, [1], [23], [], []),
        21: (_line((10, 10), (10, 70)), False, [11], [], [], []),
        22: (_line((20, 0), (80, 0)), False, [12], [], [], []),
        23: (_line((10, -10), (10, -70)), False, [13], [], [], []),
    }
    ids = list(lanes)
    pts = [np.concatenate([lanes[i][0], np.zeros((len(lanes[i][0]), 1))], 1) for i in ids]
    start = np.concatenate([[0], np.cumsum([len(p) for p in pts])]).astype(np.int64)
    n = len(ids)
    return MapPolylines(
        feature_id=np.asarray(ids, np.int64), feature_type=np.full(n, MapType.LANE, np.int8),
        feature_subtype=np.full(n, 2, np.int8), start=start, points=np.concatenate(pts).astype(np.float32),
        speed_limit_mph=np.full(n, 30.0, np.float32), interpolating=np.array([lanes[i][1] for i in ids]),
        entry_lanes=Ragged.from_rows([lanes[i][2] for i in ids]),
        exit_lanes=Ragged.from_rows([lanes[i][3] for i in ids]),
        left_neighbors=Ragged.from_rows([lanes[i][4] for i in ids]),
        right_neighbors=Ragged.from_rows([lanes[i][5] for i in ids]),
        stop_sign_lanes=Ragged.from_rows([[] for _ in ids]))


def _path(*points, steps=80):
    """A trajectory [steps, 2] along the polyline through ``points``, at constant speed."""
    pts = np.asarray(points, float)
    seg = np.hypot(*np.diff(pts, axis=0).T)
    s = np.concatenate([[0], np.cumsum(seg)])
    at = np.linspace(0, s[-1], steps)
    return np.stack([np.interp(at, s, pts[:, 0]), np.interp(at, s, pts[:, 1])], -1)


def _standing(x, y, steps=80):
    return np.tile([x, y], (steps, 1)).astype(float)


@pytest.mark.parametrize("name, path, heading, others, want", [
    ("left turn", _path((-40, 0), (0, 0), (7.07, 2.93), (10, 10), (10, 40)), math.pi / 2, None, "turn_left"),
    ("straight through", _path((-40, 0), (50, 0)), 0.0, None, "straight"),
    ("right turn", _path((-40, 0), (0, 0), (7.07, -2.93), (10, -10), (10, -40)), -math.pi / 2, None, "turn_right"),
    ("lane change left", _path((-40, 0), (-25, 3.5), (-5, 3.5)), 0.0, None, "lane_change_left"),
    ("lane change right", _path((-40, 0), (-25, -3.5), (-5, -3.5)), 0.0, None, "lane_change_right"),
    ("stop mid-lane", np.concatenate([_path((-40, 0), (-20, 0), steps=40), _standing(-20, 0, 40)]), 0.0, None, "stop"),
    ("waiting at the junction", np.concatenate([_path((-40, 0), (-3, 0), steps=40), _standing(-3, 0, 40)]), 0.0,
     None, "undecided"),
    ("queueing behind a car", np.concatenate([_path((-40, 0), (-20, 0), steps=40), _standing(-20, 0, 40)]), 0.0,
     [(-13.0, 0.0)], "undecided"),
    ("still approaching the junction", _path((-40, 0), (-10, 0)), 0.0, None, "undecided"),
    ("off the lanes", _path((-40, 0), (30, 30)), 0.8, None, "other"),
])
def test_the_manoeuvre_classifier_labels_hand_made_trajectories(name, path, heading, others, want):
    graph = LaneGraph(junction_map())
    end = (path[-1, 0], path[-1, 1], heading)
    assert graph.classify((-40.0, 0.0, 0.0), end, end_speed(path), others) == want, name


def test_feasible_manoeuvres_depend_on_the_lane_and_the_reach():
    graph = LaneGraph(junction_map())
    assert graph.movement[11] == "left" and graph.movement[12] == "straight" and graph.movement[13] == "right"
    near = graph.feasible((-40.0, 0.0, 0.0), speed=10.0)
    assert near == {"turn_left", "straight", "turn_right", "lane_change_left", "lane_change_right", "stop"}
    far = graph.feasible((-75.0, 0.0, 0.0), speed=0.0)  # 32 m of reach: the junction 75 m ahead is out of it
    assert far == {"straight", "lane_change_left", "lane_change_right", "stop"}
    left_lane = graph.feasible((-40.0, 3.5, 0.0), speed=10.0)  # lane 2: no exits, a right neighbour only
    assert left_lane == {"straight", "lane_change_right", "stop"}
    exit_north = graph.feasible((10.0, 30.0, math.pi / 2), speed=10.0)
    assert exit_north == {"straight", "stop"}


# ================================================================================================ forced latents


def _state_draws(policy, arrays, include_future=False, R=3):
    from niva.sim.batch import build_batch, scenario_seed

    batch = build_batch(arrays, [scenario_seed(0, a.scenario_id) for a in arrays], include_future=include_future)
    st = policy.start(batch, R, batch.seeds.copy())
    state = st["state"]
    B = batch.batch_size
    tracks = state.batch.track_index.reshape(B, R, -1)[:, 0].cpu().numpy()
    mask = state.batch.agent_mask.reshape(B, R, -1)[:, 0].cpu().numpy()
    return state.draws, np.where(mask, tracks, -1), batch


def test_forced_intention_and_style_are_honoured_by_the_sampler():
    from niva.sim.control import infer_factors
    from niva.sim.control_study import ForcedIntentionPolicy, StyleSweepPolicy
    from niva.sim.niva_policy import NivaPolicy

    model = tiny_model(num_intentions=4)
    arrays = scenarios(2)
    forced = {(arrays[0].scenario_id, 0): 3, (arrays[1].scenario_id, 2): 1}
    draws, tracks, _ = _state_draws(ForcedIntentionPolicy(forced, model=model), arrays)
    free, free_tracks, _ = _state_draws(NivaPolicy(model=model), arrays)
    assert np.array_equal(tracks, free_tracks)
    hit = 0
    for b, arr in enumerate(arrays):
        for j, t in enumerate(tracks[b]):
            k = forced.get((arr.scenario_id, int(t)))
            if k is not None:
                assert (draws.intention[b, :, j] == k).all()
                hit += 1
            else:  # everything else as the unconditioned policy draws it for the same seed
                assert torch.equal(draws.intention[b, :, j], free.intention[b, :, j])
    assert hit == 2
    assert torch.equal(draws.style, free.style) and torch.equal(draws.noise, free.noise)

    u = np.array([0.5, 0.5, 0.5, 0.5], np.float32)
    chosen = {(arrays[0].scenario_id, 1)}
    draws, tracks, _ = _state_draws(StyleSweepPolicy(chosen, u, 1.5, model=model), arrays, include_future=True)
    from niva.data.features import collate, scene_features
    from niva.sim.control_study import feature_config

    swept = 0
    for b, arr in enumerate(arrays):
        scene = scene_features(arr, feature_config(model.cfg, arr))
        q = infer_factors(model, collate([scene]))
        row = {int(t): j for j, t in enumerate(scene.track_index)}
        for j, t in enumerate(tracks[b]):
            if t < 0:
                continue
            b_drawn = draws.style[b, :, j]
            mean = q.style_mean[0, row[int(t)]]
            assert (draws.intention[b, :, j] == q.intention[0, row[int(t)]]).all()
            if (arr.scenario_id, int(t)) in chosen:
                swept += 1
                assert torch.allclose(b_drawn @ torch.from_numpy(u), torch.full((3,), 1.5), atol=1e-5)
                resid = mean - (mean @ torch.from_numpy(u)) * torch.from_numpy(u)
                assert torch.allclose(b_drawn - (b_drawn @ torch.from_numpy(u))[:, None] * torch.from_numpy(u),
                                      resid.expand(3, -1), atol=1e-5)  # the rest of the driver is kept
            else:
                assert torch.allclose(b_drawn, mean.expand(3, -1), atol=1e-5)
    assert swept == 1


# ================================================================================================ end to end


@pytest.fixture(scope="module")
def tiny_split(tmp_path_factory):
    from niva.data.synth.writer import write_dataset

    out = tmp_path_factory.mktemp("control_synth")
    write_dataset(out, {"training": 3, "validation": 2}, seed=5, profile="tiny",
                  options={"num_agents": 10, "small_map": True}, progress=False)
    return out


def test_the_study_runs_end_to_end_and_resumes(tiny_split, tmp_path):
    from niva.cli import main
    from niva.jobs.control_study import StudySettings, run_study

    model = tiny_model(num_intentions=3)
    out = tmp_path / "control"
    settings = StudySettings(data=str(tiny_split), out=str(out), rollouts=2, realism_rollouts=2,
                             styles=(-1.0, 0.0, 1.0), bootstrap=100, min_future_steps=20, progress=False, examples=2)
    doc = run_study(settings, model=model)
    for key in ("intention_nmi", "style_spearman", "forced_intention_success", "style_monotonic_fraction",
                "realism_unconditioned", "realism_inferred_latents"):
        assert {"value", "ci95", "n"} <= set(doc[key]), key
        assert doc[key]["n"] > 0, key
    assert 0.0 <= doc["intention_nmi"]["value"] <= 1.0
    assert set(doc["intention_nmi"]["by_type"]) == {"vehicle", "cyclist"}
    assert "baseline_intention_nmi_kmeans" in doc and "baseline_style_spearman_mean_speed" in doc
    assert doc["targets"]["intention_nmi"]["target"] == ">= 0.6"
    assert doc["targets"]["style_spearman"]["met"] in (True, False)
    assert len(doc["fit"]["mapping"]) == 3
    saved = json.loads((out / "control.json").read_text())
    assert saved["forced_intention_success"]["n"] == doc["forced_intention_success"]["n"]
    assert "intention NMI" in (out / "table.md").read_text()
    for png in ("nmi_heatmap.png", "style_sweep.png", "forced_examples.png"):
        assert (out / png).stat().st_size > 1000, png

    stamps = {p.name: p.stat().st_mtime_ns for p in (out / "cache").glob("*.npz")}
    assert {"agents_train.npz", "agents_val.npz", "unforced.npz", "sweep_0.npz", "realism_inferred.npz"} <= set(stamps)
    again = run_study(settings, model=model)  # every stage cached: nothing is redone
    assert {p.name: p.stat().st_mtime_ns for p in (out / "cache").glob("*.npz")} == stamps
    assert again["intention_nmi"] == doc["intention_nmi"]
    assert again["forced_intention_success"]["value"] == doc["forced_intention_success"]["value"]

    (out / "nmi_heatmap.png").unlink()
    assert main(["plot", "--control", "--study", str(out)]) == 0
    assert (out / "nmi_heatmap.png").is_file()


def test_without_ground_truth_the_control_parts_still_run(tiny_split, tmp_path):
    """A real data set has no latents sidecar: intention / style recovery drop out, the intention map comes from
    the lane-graph labels of the logged training futures, the sweep uses the speed direction."""
    import shutil

    from niva.jobs.control_study import StudySettings, run_study

    data = tmp_path / "no_truth"
    shutil.copytree(tiny_split, data, ignore=shutil.ignore_patterns("latents"))
    settings = StudySettings(data=str(data), out=str(tmp_path / "out"), rollouts=1, styles=(-1.0, 1.0),
                             bootstrap=100, min_future_steps=20, progress=False, examples=1,
                             stages=("intention", "style", "forced", "sweep"))
    doc = run_study(settings, model=tiny_model(num_intentions=3))
    assert "intention_nmi" not in doc and "style_spearman" not in doc
    assert doc["fit"]["mapping_source"].startswith("lane-graph")
    assert doc["fit"]["sweep_direction"] == "direction_speed"
    assert doc["forced_intention_success"]["n"] > 0 and doc["style_monotonic_fraction"]["n"] > 0
    assert doc["targets"]["intention_nmi"]["met"] is None


def test_a_labelled_model_replays_the_log_with_the_codes_it_trained_with():
    """A model trained with weak intention labels infers a logged agent's code as it trained: the lane-graph
    label's code where there is one (``infer_factors`` on a labelled batch; the oracle and the style sweep attach
    the labels), the E-step elsewhere; unlabelled batches and label-free models keep the E-step alone."""
    from niva.data.features import attach_intention_labels, collate, scene_features
    from niva.data.lane_graph import manoeuvre_labels
    from niva.sim.control import infer_factors
    from niva.sim.control_study import feature_config
    from niva.sim.niva_policy import NivaOracleLatentsPolicy

    model = tiny_model(num_intentions=6, intention_prior="conditional", intention_labels="lane_graph")
    arrays = scenarios(2)
    scenes = [attach_intention_labels(scene_features(a, feature_config(model.cfg, a)), a) for a in arrays]
    for scene, arr in zip(scenes, arrays):
        assert np.array_equal(scene.intention_label, manoeuvre_labels(arr, scene.track_index))
    batch = collate(scenes)
    lab = batch.intention_label
    assert bool((lab >= 0).any()) and bool((lab < 0).any())
    estep = infer_factors(model, collate([scene_features(a, feature_config(model.cfg, a)) for a in arrays]))
    q = infer_factors(model, batch)
    seen = lab >= 0
    assert torch.equal(q.intention[seen], lab[seen])
    torch.testing.assert_close(q.intention_probs[~seen], estep.intention_probs[~seen])
    draws, tracks, _ = _state_draws(NivaOracleLatentsPolicy(model=model), arrays, include_future=True)
    for b in range(len(arrays)):
        row = {int(t): j for j, t in enumerate(batch.track_index[b].tolist())}
        for j, t in enumerate(tracks[b]):
            if t >= 0:  # every rollout drives with the inferred code
                assert (draws.intention[b, :, j] == q.intention[b, row[int(t)]]).all()
    plain = tiny_model(num_intentions=6, intention_prior="conditional")
    plain.load_state_dict(model.state_dict())
    torch.testing.assert_close(infer_factors(plain, batch).intention_probs, estep.intention_probs)


def test_the_training_posterior_nmi_reads_labels_where_the_lane_graph_has_them():
    import dataclasses

    from niva.sim.control_measures import intention_measures, labelled_codes

    val = dataclasses.replace(
        _agent_table(np.zeros(6), np.zeros((6, 10))),
        log_label=np.array(["turn_left", "undecided", "straight", "other", "stop", "turn_right"]),
        intention_probs=np.eye(6, dtype=np.float32)[[5, 4, 5, 3, 0, 5]],
        true_intention=np.array(["turn_left", "stop", "straight", "lane_change_left", "stop", "turn_right"]))
    assert labelled_codes(val).tolist() == [0, 4, 1, 3, 5, 2]
    got = intention_measures(val, 6, n_resamples=20, labelled=True)
    assert got["labelled"]["value"] == pytest.approx(nmi(labelled_codes(val), val.true_intention))
    assert "labelled" not in intention_measures(val, 6, n_resamples=20)
