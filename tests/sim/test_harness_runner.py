"""The runner and the policies: closed-loop compliance, baselines, determinism, resume, registry."""

from __future__ import annotations

import json

import numpy as np
import pytest
from harness_fixtures import rollout_bytes, write_shards
from scenario_builder import FUTURE_SENTINEL, history_only, two_lane_scenario

from niva.data.scenario import scenario_from_proto
from niva.jobs.rollout_writer import RunConfigMismatch, run_rollouts
from niva.sim.baselines import ConstantVelocityPolicy, LogReplayPolicy
from niva.sim.batch import build_batch, scenario_seed, signal_schedule
from niva.sim.policy import Policy
from niva.sim.registry import available_policies, get_policy
from niva.sim.runner import simulate_batch
from niva.wosac.rollout_folder import read_timing
from niva.wosac.submission import from_scenario_rollouts, read_scenario_rollouts


class SpyPolicy(Policy):
    """Moves every agent 1 m along x per step and records what it was shown."""

    name = "spy"

    def __init__(self):
        self.seen = []

    def start(self, batch, num_rollouts, seeds):
        self.batch = batch
        return {"last": None}

    def step(self, state, t, obs):
        self.seen.append(obs)
        if state["last"] is not None:  # the runner fed back exactly what we returned
            np.testing.assert_array_equal(obs.past[:, :, :, -1], state["last"])
        nxt = obs.past[:, :, :, -1].copy()
        nxt[..., 0] += 1.0
        state["last"] = nxt
        return nxt, state


def _all_arrays(obj, depth=0):
    if isinstance(obj, np.ndarray):
        yield obj
    elif depth < 4 and hasattr(obj, "__dataclass_fields__"):
        for name in obj.__dataclass_fields__:
            yield from _all_arrays(getattr(obj, name), depth + 1)
    elif depth < 4 and isinstance(obj, (tuple, list)):
        for item in obj:
            yield from _all_arrays(item, depth + 1)


def test_policy_sees_only_the_past_and_its_own_outputs():
    protos = [two_lane_scenario(f"c{k}", num_agents=3 + k, future_sentinel=True) for k in range(2)]
    batch = build_batch([scenario_from_proto(p) for p in protos], [1, 2])
    spy = SpyPolicy()
    out = simulate_batch(spy, batch, num_rollouts=3)
    assert not any(np.any(a == 4) for a in _all_arrays(spy.batch) if a.dtype == np.int8 and a.ndim == 2
                   and a.shape[0] == 11)  # the STOP phase (steps >= 60) is not in the batch's signals
    assert len(spy.seen) == 80
    # Nothing the policy can reach holds the logged future (every future x is the sentinel).
    reachable = list(_all_arrays(spy.batch)) + [a for obs in spy.seen for a in _all_arrays(obs)]
    assert all(not np.any(np.isclose(a, FUTURE_SENTINEL)) for a in reachable if a.dtype.kind == "f")
    assert spy.batch.logged_future is None and all(s.num_steps == 11 for s in spy.batch.scenarios)
    for t, obs in enumerate(spy.seen):
        assert obs.past.shape[3] == 11 + t and obs.past_valid.shape[2] == 11 + t
        assert np.isfinite(obs.past[batch.agent_mask[:, None, :].repeat(3, 1)]).all()
        with pytest.raises(ValueError):
            obs.past[0, 0, 0, 0, 0] = 0.0  # read-only: history cannot be rewritten
    # Closed loop: step t is the step-10 state plus t + 1 metres.
    x10 = batch.history[0, :3, 10, 0]
    expected = np.broadcast_to(x10[None, :, None] + np.arange(1, 81), (3, 3, 80))
    np.testing.assert_allclose(out[0].trajectory[:, :, :, 0], expected, rtol=1e-6)


def test_signal_state_is_that_steps_log_or_none_without_it():
    full = scenario_from_proto(two_lane_scenario("f"))
    test = scenario_from_proto(history_only(two_lane_scenario("h")))
    spy = SpyPolicy()
    simulate_batch(spy, build_batch([full, test], [0, 0]), 1, signal_schedule([full, test]))
    lane = list(full.signals.lane_id).index(1)
    for t, obs in enumerate(spy.seen):
        np.testing.assert_array_equal(obs.signal_state[0], full.signals.state[11 + t])
        assert obs.signal_state[0][lane] == (6 if 11 + t < 60 else 4)  # GO, then STOP
        assert obs.signal_state[1] is None  # the test split has no future signals


def test_constant_velocity_is_the_tutorials_linear_extrapolation():
    arrays = scenario_from_proto(two_lane_scenario("cv"))
    ro = simulate_batch(ConstantVelocityPolicy(), build_batch([arrays], [0]), 2)[0]
    sim = arrays.is_sim_agent
    x, y, z, h = (getattr(arrays.tracks, f)[sim] for f in ("x", "y", "z", "heading"))
    steps = np.arange(1, 81)
    np.testing.assert_allclose(ro.trajectory[0, :, :, 0], x[:, 10:11] + steps * (x[:, 10:11] - x[:, 9:10]), rtol=1e-5)
    np.testing.assert_allclose(ro.trajectory[0, :, :, 2], np.repeat(z[:, 10:11], 80, 1))
    np.testing.assert_allclose(ro.trajectory[0, :, :, 3], np.repeat(h[:, 10:11], 80, 1))
    np.testing.assert_array_equal(ro.trajectory[0], ro.trajectory[1])  # deterministic without noise


def test_log_replay_copies_the_log_like_the_official_oracle():
    proto = two_lane_scenario("lr")
    arrays = scenario_from_proto(proto)
    batch = build_batch([arrays], [0], include_future=True)
    ro = simulate_batch(LogReplayPolicy(), batch, 2)[0]
    # converters.scenario_to_joint_scene copies the states of steps 11..90 whatever their validity.
    sim_tracks = [t for t in proto.tracks if t.states[10].valid]
    expected = np.array([[[s.center_x, s.center_y, s.center_z, s.heading] for s in t.states[11:]]
                         for t in sim_tracks], np.float32)
    np.testing.assert_array_equal(ro.trajectory[0], expected)
    assert ro.trajectory[0, 1, 50 - 11, 0] == 0.0  # an invalid logged step, copied as logged
    held = simulate_batch(LogReplayPolicy(invalid="hold"), batch, 1)[0]
    np.testing.assert_array_equal(held.trajectory[0, 1, 50 - 11], expected[1, 49 - 11])  # last valid state held
    with pytest.raises(ValueError, match="no future"):
        build_batch([scenario_from_proto(history_only(proto))], [0], include_future=True)


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    write_shards(root, num_shards=2, per_shard=3)
    return str(root / "*.tfrecord-*")


def test_rollouts_do_not_depend_on_batching_or_workers(tmp_path, shards):
    kw = dict(policy_kwargs={"noise_std": 0.3}, progress=False, num_rollouts=4)
    run_rollouts("constant-velocity", shards, tmp_path / "a", batch_size=1, **kw)
    run_rollouts("constant-velocity", shards, tmp_path / "b", batch_size=4, workers=2, **kw)
    run_rollouts("constant-velocity", shards, tmp_path / "c", seed=1, batch_size=4, **kw)
    a, b, c = rollout_bytes(tmp_path / "a"), rollout_bytes(tmp_path / "b"), rollout_bytes(tmp_path / "c")
    assert len(a) == 6 and a == b
    assert all(a[k] != c[k] for k in a)  # another seed, other noise
    traj = from_scenario_rollouts(read_scenario_rollouts(tmp_path / "a" / "rollouts" / "s0_0.binproto")).trajectory
    assert not np.array_equal(traj[0], traj[1])  # the rollouts differ from each other
    assert scenario_seed(0, "s0_0") == scenario_seed(0, "s0_0") != scenario_seed(0, "s0_1")


class ExplodingPolicy(ConstantVelocityPolicy):
    name = "exploding"

    def __init__(self, fail_after: int):
        super().__init__()
        self.calls, self.fail_after = 0, fail_after

    def start(self, batch, num_rollouts, seeds):
        self.calls += 1
        if self.calls > self.fail_after:
            raise RuntimeError("killed")
        return super().start(batch, num_rollouts, seeds)


def test_resume_after_a_crash_skips_what_is_done(tmp_path, shards):
    with pytest.raises(RuntimeError, match="killed"):
        run_rollouts(ExplodingPolicy(fail_after=2), shards, tmp_path, batch_size=2, progress=False, num_rollouts=2)
    done = rollout_bytes(tmp_path)
    assert len(done) == 3  # shard 0 (a batch of two, then one) made it to disk, shard 1 crashed
    assert not [p for p in (tmp_path / "rollouts").iterdir() if ".tmp" in p.name]  # no partial files
    resumed = run_rollouts(ExplodingPolicy(fail_after=99), shards, tmp_path, batch_size=2, progress=False,
                           num_rollouts=2)
    assert (resumed.simulated, resumed.skipped) == (3, 3)
    after = rollout_bytes(tmp_path)
    assert len(after) == 6 and all(after[k] == v for k, v in done.items())
    timing = read_timing(tmp_path)
    assert set(timing) == {p[: -len(".binproto")] for p in after}
    assert all(rec["ms"] >= 0 and rec["num_rollouts"] == 2 for rec in timing.values())
    manifest = json.loads((tmp_path / "rollouts" / "_run.json").read_text())
    assert manifest["policy"] == "exploding" and manifest["num_rollouts"] == 2


def test_rerun_with_other_settings_is_refused(tmp_path, shards):
    run_rollouts("constant-velocity", shards, tmp_path, max_scenarios=1, progress=False, num_rollouts=2)
    with pytest.raises(RunConfigMismatch, match="seed"):
        run_rollouts("constant-velocity", shards, tmp_path, max_scenarios=1, progress=False, num_rollouts=2, seed=5)


def test_max_scenarios_takes_the_first_in_data_order(tmp_path, shards):
    s = run_rollouts("constant-velocity", shards, tmp_path, max_scenarios=4, workers=2, progress=False,
                     num_rollouts=2)
    assert s.simulated == 4 and s.scenario_ids == ["s0_0", "s0_1", "s0_2", "s1_0"]
    assert sorted(rollout_bytes(tmp_path)) == ["s0_0.binproto", "s0_1.binproto", "s0_2.binproto", "s1_0.binproto"]


def test_registry():
    assert {"constant-velocity", "log-replay", "niva"} <= set(available_policies())
    assert get_policy("constant-velocity", noise_std=0.1).noise_std == 0.1
    assert get_policy("log-replay").uses_logged_future and not get_policy("constant-velocity").uses_logged_future
    with pytest.raises(KeyError, match="unknown policy"):
        get_policy("nope")
    with pytest.raises(TypeError, match="does not take checkpoint"):
        get_policy("constant-velocity", checkpoint="x.pt")
