"""Every fast feature against the official feature code (TensorFlow), on fixture scenes and crafted inputs."""

from __future__ import annotations

import os

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

import math  # noqa: E402
from types import SimpleNamespace  # noqa: E402

import fast_fixtures as ff  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import tensorflow as tf  # noqa: E402
import torch  # noqa: E402
from scenario_builder import parity_scenario  # noqa: E402
from waymo_open_dataset.protos import map_pb2, sim_agents_metrics_pb2  # noqa: E402
from waymo_open_dataset.utils.sim_agents import converters  # noqa: E402
from waymo_open_dataset.wdl_limited.sim_agents_metrics import (  # noqa: E402
    estimators,
    interaction_features,
    map_metric_features,
    metric_features,
    trajectory_features,
)

from niva.wosac.fast import estimators as est  # noqa: E402
from niva.wosac.fast.batch import _segments, collate  # noqa: E402
from niva.wosac.fast.interaction import distance_to_nearest_object, time_to_collision  # noqa: E402
from niva.wosac.fast.kinematics import kinematic_features  # noqa: E402
from niva.wosac.fast.map_features import distance_to_road_edge  # noqa: E402
from niva.wosac.fast.prepare import prepare, road_edge_table  # noqa: E402
from niva.wosac.fast.scoring import compute_features  # noqa: E402

FEATURES = ("linear_speed", "linear_acceleration", "angular_speed", "angular_acceleration",
            "distance_to_nearest_object", "time_to_collision", "distance_to_road_edge")


def _official(scenario, joint_scene, log: bool):
    return metric_features.compute_metric_features(scenario, joint_scene, use_log_validity=log)


@pytest.mark.parametrize("seed,island_longest", [(3, False), (4, True)])
def test_all_features_match_official_metric_features(seed, island_longest):
    """Log features (with invalid steps) and two rollouts (noisy, deliberately bad), every feature."""
    sc = parity_scenario(seed, n_agents=7, island_longest=island_longest)
    traj = np.concatenate([ff.constant_velocity(sc, 1, noise=0.8, seed=seed), ff.bad_rollouts(sc, 4, seed)[[0, 2]]])
    ro = ff.rollouts_from_array(sc, traj)
    feats = compute_features(collate([prepare(sc, ro)]))
    scenes = [converters.scenario_to_joint_scene(sc)] + list(ro.joint_scenes)
    for a, scene in enumerate(scenes):
        off = _official(sc, scene, log=(a == 0))
        valid = off.valid.numpy()[0]
        np.testing.assert_array_equal(feats.valid[0, a].numpy(), valid)
        for name in FEATURES:
            ref = getattr(off, name).numpy()[0]
            got = getattr(feats, name)[0, a].numpy()
            # Compare where the metric reads them (log-valid steps) and everywhere for the rollouts.
            mask = valid if a == 0 else np.ones_like(valid)
            np.testing.assert_allclose(got[mask], ref[mask], rtol=1e-4, atol=2e-3, equal_nan=True,
                                       err_msg=f"{name}, sample {a}")
        np.testing.assert_array_equal((feats.distance_to_nearest_object[0, a] < 0).numpy() & valid,
                                      off.collision_per_step.numpy()[0] & valid)
        np.testing.assert_array_equal((feats.distance_to_road_edge[0, a] > 0).numpy() & valid,
                                      off.offroad_per_step.numpy()[0] & valid)
        np.testing.assert_array_equal(feats.traffic_light_violation[0, a].numpy(),
                                      off.traffic_light_violation_per_step.numpy()[0])
        np.testing.assert_allclose(feats.ade[0, a].numpy(), off.average_displacement_error.numpy()[0], atol=1e-4)
    # The fixture must actually exercise the events.
    assert feats.traffic_light_violation[0].any() and (feats.distance_to_nearest_object[0] < 0).any()
    assert (feats.distance_to_road_edge[0, 1:] > 0).any()


def test_kinematics_wrap_headings_like_official():
    rng = np.random.default_rng(0)
    x, y, z = (rng.normal(0, 3, (5, 91)).cumsum(-1).astype(np.float32) for _ in range(3))
    h = (rng.normal(0, 0.9, (5, 91)).cumsum(-1) % (2 * math.pi) - math.pi).astype(np.float32)
    ref = trajectory_features.compute_kinematic_features(x, y, z, h, seconds_per_step=0.1)
    got = kinematic_features(*(torch.from_numpy(v) for v in (x, y, z, h)))
    for r, g in zip(ref, got):
        np.testing.assert_allclose(g.numpy(), r.numpy(), rtol=1e-5, atol=1e-3, equal_nan=True)


def _boxes(rng, n, t):
    x = rng.uniform(0, 12, (n, t)).astype(np.float32)
    y = rng.uniform(0, 6, (n, t)).astype(np.float32)
    length = rng.uniform(0.5, 5, (n, t)).astype(np.float32)
    width = rng.uniform(0.5, 2.5, (n, t)).astype(np.float32)
    heading = rng.uniform(-math.pi, math.pi, (n, t)).astype(np.float32)
    return x, y, length, width, heading


def test_nearest_object_and_ttc_on_crafted_boxes():
    """Overlapping and distant boxes, invalid steps, a step where no other object is valid."""
    rng = np.random.default_rng(1)
    n, t, e = 6, 30, 3
    x, y, length, width, heading = _boxes(rng, n, t)
    heading[:, :10] = rng.normal(0, 0.1, (n, 10)).astype(np.float32)  # aligned: exercises the TTC "following"
    valid = rng.uniform(size=(n, t)) > 0.2
    valid[1:, 5] = False  # nobody else valid: distance 1e10, TTC 5
    eval_mask = np.zeros(n, bool)
    eval_mask[:e] = True
    kw = dict(center_x=x, center_y=y, length=length, width=width, heading=heading, valid=valid,
              evaluated_object_mask=eval_mask)
    ref = interaction_features.compute_distance_to_nearest_object(
        center_z=np.zeros_like(x), height=np.ones_like(x), **kw).numpy()
    tt = lambda v: torch.from_numpy(np.ascontiguousarray(v))[None]  # noqa: E731
    got = distance_to_nearest_object(tt(x), tt(y), tt(length), tt(width), tt(heading), tt(valid), e)[0].numpy()
    assert (ref < 0).any() and (ref > 1e9).any()
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-4)
    ref_ttc = interaction_features.compute_time_to_collision_with_object_in_front(
        seconds_per_step=0.1, **kw).numpy()
    dpos = np.stack([x, y, np.zeros_like(x)])
    speed = np.full_like(x, np.nan)
    speed[:, 1:-1] = np.linalg.norm((dpos[..., 2:] - dpos[..., :-2]) / 2, axis=0) / 0.1
    got_ttc = time_to_collision(tt(x), tt(y), tt(length), tt(width), tt(heading), tt(valid), e, tt(speed))[0]
    assert (ref_ttc < 5).any()
    np.testing.assert_allclose(got_ttc.numpy(), ref_ttc, rtol=1e-4, atol=1e-4)


def _mp(x, y, z=0.0):
    return map_pb2.MapPoint(x=x, y=y, z=z)


@pytest.mark.parametrize("offset", [0.0, 8000.0])
def test_road_edge_distance_on_crafted_polylines(offset):
    """Cyclic longest polyline (official wrap), a shorter cyclic one (no wrap), duplicate points, an overpass;
    also far from the origin, where WOMD's global coordinates put float32 rounding near 1e-3 m."""
    rng = np.random.default_rng(2)
    _mp = lambda x, y, z=0.0: map_pb2.MapPoint(x=x + offset, y=y - offset / 2, z=z)  # noqa: E731
    ang = np.linspace(0, 2 * math.pi, 24, endpoint=False)
    ring = [_mp(10 * math.cos(a), 10 * math.sin(a), 0.0) for a in ang] + [_mp(10.2, 0.1)]
    small = [_mp(3 + math.cos(a), 2 * math.sin(a), 0.0) for a in ang[::4]] + [_mp(4.1, 0.0)]
    line = [_mp(-20, -12), _mp(-5, -12), _mp(-5, -12), _mp(0, -13), _mp(20, -12)]
    over = [_mp(-15, -15, 6.0), _mp(15, 15, 6.0)]
    polylines = [ring, small, line, over]
    n, t = 4, 40
    x = (rng.uniform(-14, 14, (n, t)) + offset).astype(np.float32)
    y = (rng.uniform(-14, 14, (n, t)) - offset / 2).astype(np.float32)
    z = rng.uniform(0, 1.5, (n, t)).astype(np.float32)
    length, width = rng.uniform(1, 5, (n, t)).astype(np.float32), rng.uniform(1, 2, (n, t)).astype(np.float32)
    height = np.full((n, t), 1.5, np.float32)
    heading = rng.uniform(-3, 3, (n, t)).astype(np.float32)
    valid = rng.uniform(size=(n, t)) > 0.1
    eval_mask = np.array([True, True, False, True])
    ref = map_metric_features.compute_distance_to_road_edge(
        center_x=x, center_y=y, center_z=z, length=length, width=width, height=height, heading=heading,
        valid=valid, evaluated_object_mask=eval_mask, road_edge_polylines=polylines).numpy()
    table = road_edge_table([np.array([(p.x, p.y, p.z) for p in pl], np.float32) for pl in polylines])
    batch = SimpleNamespace(road_edges=_segments([table], 3, ["prev", "next", "convex_before", "convex_after"], "cpu"))
    sel = eval_mask
    xyzh = torch.from_numpy(np.stack([x, y, z, heading], -1)[sel])[None, None]
    lwh = torch.from_numpy(np.stack([length, width, height], -1)[sel])[None]
    got = distance_to_road_edge(batch, xyzh, lwh, torch.from_numpy(valid[sel])[None, None])[0, 0].numpy()
    assert (ref[valid[sel]] > 0).any() and (ref[valid[sel]] < 0).any()
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-4 if offset == 0 else 5e-3)


def _hist_cfg(lo, hi, n, pseudo=0.1):
    return sim_agents_metrics_pb2.SimAgentMetricsConfig.HistogramEstimate(
        min_val=lo, max_val=hi, num_bins=n, additive_smoothing_pseudocount=pseudo)


def test_histogram_nan_lands_in_last_bin_like_official():
    rng = np.random.default_rng(3)
    cfg = _hist_cfg(-0.628, 0.628, 11)
    sim = rng.normal(0, 0.4, (4, 96)).astype(np.float32)
    sim[:, :7] = np.nan
    sim[0, 7:20] = 5.0  # clipped into the last bin too
    log = rng.normal(0, 0.4, (4, 12)).astype(np.float32)
    log[:, 0] = np.nan
    log[1, 1] = -0.628  # exactly the lower edge
    ref = estimators.histogram_estimate(cfg, tf.constant(log), tf.constant(sim)).numpy()
    got = est.histogram_log_prob(cfg, torch.from_numpy(log), torch.from_numpy(sim)).numpy()
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-6)
    # A NaN log sample scores exactly like a sample in the last bin, and the NaN sim samples count there.
    at_max = est.histogram_log_prob(cfg, torch.full((4, 1), 0.628), torch.from_numpy(sim)).numpy()[:, 0]
    np.testing.assert_allclose(got[:, 0], at_max, rtol=1e-6)
    without_nan = est.histogram_log_prob(cfg, torch.full((4, 1), 0.628), torch.from_numpy(sim[:, 7:])).numpy()[:, 0]
    assert np.all(np.abs(without_nan - at_max) > 1e-3)


def test_histogram_edges_equal_tf_linspace():
    for lo, hi, n in ((0.0, 25.0, 10), (-12.0, 12.0, 11), (-0.628, 0.628, 11), (-3.14, 3.14, 11), (-5.0, 40.0, 10),
                      (0.0, 5.0, 10), (-20.0, 40.0, 10)):
        cfg = _hist_cfg(lo, hi, n)
        ref = tf.cast(tf.linspace(cfg.min_val, cfg.max_val, cfg.num_bins + 1), tf.float32).numpy()
        np.testing.assert_array_equal(est.histogram_edges(cfg.min_val, cfg.max_val, cfg.num_bins).numpy(), ref)


def test_kernel_density_and_bernoulli_like_official():
    rng = np.random.default_rng(4)
    kde = sim_agents_metrics_pb2.SimAgentMetricsConfig.KernelDensityEstimate(bandwidth=0.3)
    sim = rng.normal(0, 1, (3, 50)).astype(np.float32)
    log = rng.normal(0, 1, (3, 7)).astype(np.float32)
    ref = estimators.kernel_density_estimate(kde, log, sim).numpy()
    got = est.kde_log_prob(kde, torch.from_numpy(log), torch.from_numpy(sim)).numpy()
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-5)
    bern = sim_agents_metrics_pb2.SimAgentMetricsConfig.BernoulliEstimate(additive_smoothing_pseudocount=0.001)
    sim_b = rng.uniform(size=(5, 32)) > 0.7
    log_b = rng.uniform(size=(5, 1)) > 0.5
    ref_b = estimators.bernoulli_estimate(bern, tf.constant(log_b), tf.constant(sim_b)).numpy()
    fc = sim_agents_metrics_pb2.SimAgentMetricsConfig.FeatureConfig(bernoulli=bern)
    got_b = est.log_likelihood_scenario_level(fc, torch.from_numpy(log_b[:, 0])[None],
                                              torch.from_numpy(sim_b.T)[None], torch.ones(1, 5, dtype=torch.bool))
    np.testing.assert_allclose(got_b[0].numpy(), ref_b[:, 0], rtol=1e-5, atol=1e-6)


def test_non_independent_and_scene_level_estimators_like_official():
    """Config variants the challenge configs do not use, for user configs: per-step and aggregate_objects."""
    rng = np.random.default_rng(5)
    sim = rng.normal(5, 3, (6, 3, 9)).astype(np.float32)
    log = rng.normal(5, 3, (3, 9)).astype(np.float32)
    for indep in (False, True):
        for agg in (False, True):
            fc = sim_agents_metrics_pb2.SimAgentMetricsConfig.FeatureConfig(
                histogram=_hist_cfg(0, 10, 7), independent_timesteps=indep, aggregate_objects=agg)
            ref = estimators.log_likelihood_estimate_timeseries(fc, tf.constant(log), tf.constant(sim)).numpy()
            got = est.log_likelihood_timeseries(fc, torch.from_numpy(log)[None], torch.from_numpy(sim)[None],
                                                torch.ones(1, 3, dtype=torch.bool))[0].numpy()
            np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-6, err_msg=f"indep={indep} agg={agg}")
