"""Rollouts <-> ScenarioRollouts: the round trip, every malformed case, and the metadata file."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scenario_builder import two_lane_scenario

from niva.data.scenario import scenario_from_proto
from niva.sim.baselines import ConstantVelocityPolicy
from niva.sim.batch import build_batch
from niva.sim.rollouts import Rollouts
from niva.sim.runner import simulate_batch
from niva.wosac.submission import (
    SubmissionError,
    export_rollouts,
    from_scenario_rollouts,
    list_rollout_files,
    read_scenario_rollouts,
    sim_agent_ids,
    to_scenario_rollouts,
)
from niva.wosac.submission_metadata import MetadataError, load_metadata

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def scenario():
    return two_lane_scenario("abc123", num_agents=4)


@pytest.fixture(scope="module")
def rollouts(scenario) -> Rollouts:
    arrays = scenario_from_proto(scenario)
    batch = build_batch([arrays], [7])
    return simulate_batch(ConstantVelocityPolicy(noise_std=0.5), batch, 32)[0]


def test_round_trip_is_exact_and_officially_valid(tmp_path, scenario, rollouts):
    path = export_rollouts(rollouts, scenario, tmp_path)  # runs submission_specs.validate_scenario_rollouts
    assert path == tmp_path / "abc123.binproto"
    back = from_scenario_rollouts(read_scenario_rollouts(path))
    assert back.scenario_id == "abc123"
    np.testing.assert_array_equal(back.object_id, rollouts.object_id)
    np.testing.assert_array_equal(back.trajectory, rollouts.trajectory)  # float32 in, float32 out: bit-exact
    assert list(back.object_id) == sim_agent_ids(scenario)  # every sim agent, in track order


def _with(rollouts: Rollouts, trajectory=None, object_id=None, scenario_id=None) -> Rollouts:
    return Rollouts(scenario_id=rollouts.scenario_id if scenario_id is None else scenario_id,
                    object_id=rollouts.object_id if object_id is None else object_id,
                    trajectory=rollouts.trajectory if trajectory is None else trajectory)


def _nan_at(tr, value):
    tr = tr.copy()
    tr[5, 2, 40, 1] = value
    return tr


MALFORMED = {
    "31 rollouts": (lambda r: _with(r, trajectory=r.trajectory[:31]), "31 joint scenes, expected 32", None),
    "33 rollouts": (lambda r: _with(r, trajectory=np.concatenate([r.trajectory, r.trajectory[:1]])),
                    "33 joint scenes, expected 32", None),
    "79 steps": (lambda r: _with(r, trajectory=r.trajectory[:, :, :79]), "has 79 steps", 0),
    "NaN": (lambda r: _with(r, trajectory=_nan_at(r.trajectory, np.nan)), "non-finite center_y", 2),
    "inf": (lambda r: _with(r, trajectory=_nan_at(r.trajectory, np.inf)), "non-finite center_y", 2),
    "missing sim agent": (lambda r: _with(r, trajectory=r.trajectory[:, 1:], object_id=r.object_id[1:]),
                          "missing from 32 joint scene(s)", 0),
    "extra object": (lambda r: _with(r, trajectory=np.concatenate([r.trajectory, r.trajectory[:, :1]], axis=1),
                                     object_id=np.append(r.object_id, 104)), "not a sim agent", None),
    "duplicate object": (lambda r: _with(r, trajectory=np.concatenate([r.trajectory, r.trajectory[:, :1]], axis=1),
                                         object_id=np.append(r.object_id, r.object_id[0])), "more than once", 0),
    "other scenario": (lambda r: _with(r, scenario_id="zzz"), "rollouts are for scenario zzz", None),
}


@pytest.mark.parametrize("case", list(MALFORMED))
def test_malformed_rollouts_are_refused_by_name_and_nothing_is_written(tmp_path, scenario, rollouts, case):
    make, needle, object_index = MALFORMED[case]
    bad = make(rollouts)
    with pytest.raises(SubmissionError) as err:
        export_rollouts(bad, scenario, tmp_path)
    message = str(err.value)
    assert needle in message
    assert bad.scenario_id in message  # names the scenario
    if object_index is not None:
        oid = int(rollouts.object_id[object_index])
        assert err.value.object_id == oid and f"object {oid}" in message  # names the object
    if case == "extra object":
        assert err.value.object_id == 104
    assert list(tmp_path.iterdir()) == []  # nothing written, not even a temp file


def test_fewer_rollouts_allowed_for_local_eval_only(tmp_path, scenario, rollouts):
    few = _with(rollouts, trajectory=rollouts.trajectory[:4])
    proto = to_scenario_rollouts(few, scenario, num_rollouts=4)  # official validate_joint_scene per scene
    assert len(proto.joint_scenes) == 4
    with pytest.raises(SubmissionError, match="4 joint scenes, expected 32"):
        to_scenario_rollouts(few, scenario)


def test_list_rollout_files_skips_sidecars(tmp_path, scenario, rollouts):
    export_rollouts(rollouts, scenario, tmp_path)
    (tmp_path / "_timing.jsonl").write_text("{}\n")
    (tmp_path / "._x.binproto.tmp").write_text("")
    assert [p.name for p in list_rollout_files(tmp_path)] == ["abc123.binproto"]


def test_shipped_metadata_placeholders_are_refused_unless_dry_run():
    cfg = REPO / "configs" / "submission.yaml"
    with pytest.raises(MetadataError) as err:
        load_metadata(cfg, num_model_parameters=0, policy="constant-velocity")
    for name in ("account_name", "authors", "affiliation", "method_link"):
        assert name in str(err.value)
    meta = load_metadata(cfg, num_model_parameters=1234, policy="niva", allow_placeholders=True)
    assert meta.num_model_parameters == "1234"  # `auto` took the policy's count
    assert meta.unique_method_name == "NIVA-Sim niva"
    assert meta.acknowledge_complies_with_closed_loop_requirement is True


def test_metadata_missing_and_invalid_fields_are_listed(tmp_path):
    path = tmp_path / "m.yaml"
    path.write_text("account_name: a@b.c\nunique_method_name: m\nauthors: [x]\naffiliation: y\ndescription: d\n"
                    "method_link: l\nnum_model_parameters: auto\nuses_lidar_data: false\nuses_camera_data: false\n"
                    "uses_public_model_pretraining: true\n")
    with pytest.raises(MetadataError) as err:
        load_metadata(path)
    text = str(err.value)
    assert "num_model_parameters is empty" in text  # auto without a policy count
    assert "acknowledge_complies_with_closed_loop_requirement" in text
    assert "public_model_names is empty" in text
    path.write_text(path.read_text() + "bogus_field: 1\n")
    with pytest.raises(MetadataError, match="unknown field"):
        load_metadata(path)


def test_logged_with_rollouts_pairs_each_scenario_with_its_file_in_data_order(tmp_path):
    """The reader of every diagnosis: scenarios without a rollout file are skipped, ``max_scenarios`` counts pairs."""
    from data_fixtures import write_shard

    from niva.wosac.rollout_folder import logged_with_rollouts

    protos = [two_lane_scenario(sid, num_agents=4) for sid in ("s0", "s1", "s2")]
    data = write_shard(tmp_path / "validation.tfrecord-00000-of-00001", protos)
    folder = tmp_path / "rollouts"
    for proto in (protos[0], protos[2]):
        arrays = scenario_from_proto(proto)
        export_rollouts(simulate_batch(ConstantVelocityPolicy(), build_batch([arrays], [1]), 32)[0], proto, folder)
    pairs = list(logged_with_rollouts(str(data), folder))
    assert [(s.scenario_id, r.scenario_id) for s, r in pairs] == [("s0", "s0"), ("s2", "s2")]
    assert [s.scenario_id for s, _ in logged_with_rollouts(str(data), folder, max_scenarios=1)] == ["s0"]
