"""Archive packaging and `niva validate-submission`: a good archive passes, each defect class is caught."""

from __future__ import annotations

import io
import tarfile
from pathlib import Path

import numpy as np
import pytest
from harness_fixtures import META, setup  # noqa: F401  (setup: the module-scoped rollouts fixture)
from scenario_builder import history_only, two_lane_scenario
from waymo_open_dataset.protos import sim_agents_submission_pb2 as pb

from niva.cli import main as niva_main
from niva.data.tfrecord import write_records
from niva.jobs.rollout_writer import run_rollouts
from niva.wosac.submission import list_rollout_files, read_scenario_rollouts
from niva.wosac.submission_archive import package_submission, parse_shard
from niva.wosac.validate import validate_archive


def _tar(path: Path, members: list[tuple[str, bytes]]) -> Path:
    with tarfile.open(path, "w:gz") as tar:
        for name, data in members:
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    return path


def _shard(rollouts: list, **meta_changes) -> bytes:
    fields = {**META.to_proto_fields(), **meta_changes}
    sub = pb.SimAgentsChallengeSubmission(submission_type=pb.SimAgentsChallengeSubmission.SIM_AGENTS_SUBMISSION,
                                          **fields)
    sub.scenario_rollouts.extend(rollouts)
    return sub.SerializeToString()


def test_package_then_validate_is_clean_and_sharded(setup, tmp_path):  # noqa: F811
    root, data, files = setup
    summary = package_submission(files, tmp_path / "s.tar.gz", META, max_shard_bytes=60_000, progress=False)
    assert summary.num_scenarios == 4 and summary.num_shards > 1
    with tarfile.open(summary.archive) as tar:
        names = tar.getnames()
        shards = [parse_shard(tar.extractfile(n).read()) for n in names]
    assert names == [f"submission.binproto-{i:05d}-of-{len(names):05d}" for i in range(len(names))]
    assert all(s.account_name == "me@lab.org" and s.acknowledge_complies_with_closed_loop_requirement for s in shards)
    ids = [sr.scenario_id for s in shards for sr in s.scenario_rollouts]
    assert sorted(ids) == ["t0", "t1", "t2", "t3"]
    assert shards[0].scenario_rollouts[0] == read_scenario_rollouts(files[0])  # bytes copied, not re-encoded
    report = validate_archive(summary.archive, data, progress=False)
    assert report.ok, report.format()
    assert report.num_scenarios == 4 and report.num_shards == summary.num_shards
    assert report.archive_bytes == summary.archive_bytes and "uncompressed" in report.format()
    assert niva_main(["validate-submission", str(summary.archive), "--data", data, "--quiet"]) == 0


def _defect(kind: str, setup, tmp_path) -> Path:  # noqa: F811
    root, data, files = setup
    good = [read_scenario_rollouts(f) for f in files]
    path = tmp_path / "bad.tar.gz"
    name = "submission.binproto-00000-of-00001"
    if kind == "not_gzip":
        path.write_bytes(b"plain tar, not gzip" * 10)
        return path
    if kind == "archive_truncated":
        package_submission(files, path, META, progress=False)
        data_bytes = path.read_bytes()
        path.write_bytes(data_bytes[: len(data_bytes) // 2])
        return path
    if kind == "shard_name":
        return _tar(path, [("rollouts.bin", _shard(good))])
    if kind == "shard_numbering":
        return _tar(path, [("submission.binproto-00000-of-00003", _shard(good[:2])),
                           ("submission.binproto-00002-of-00003", _shard(good[2:]))])
    if kind == "shard_parse":
        return _tar(path, [(name, b"\xff\xff\xff garbage")])
    if kind == "metadata_missing":
        return _tar(path, [(name, _shard(good, account_name=""))])
    if kind == "metadata_placeholder":
        return _tar(path, [(name, _shard(good, affiliation="CHANGE-ME"))])
    if kind == "metadata_closed_loop":
        return _tar(path, [(name, _shard(good, acknowledge_complies_with_closed_loop_requirement=False))])
    if kind == "metadata_inconsistent":
        return _tar(path, [("submission.binproto-00000-of-00002", _shard(good[:2])),
                           ("submission.binproto-00001-of-00002", _shard(good[2:], unique_method_name="other"))])
    if kind == "scenario_missing":
        return _tar(path, [(name, _shard(good[:3]))])
    if kind == "scenario_duplicate":
        return _tar(path, [(name, _shard(good + good[:1]))])
    if kind == "scenario_unknown":
        alien = pb.ScenarioRollouts()
        alien.CopyFrom(good[0])
        alien.scenario_id = "not-in-data"
        return _tar(path, [(name, _shard(good + [alien]))])
    bad = pb.ScenarioRollouts()
    bad.CopyFrom(good[1])
    if kind == "rollout_count":
        del bad.joint_scenes[31]
    elif kind == "missing_sim_agent":
        for scene in bad.joint_scenes:
            del scene.simulated_trajectories[0]
    elif kind == "extra_object":
        bad.joint_scenes[3].simulated_trajectories.add().CopyFrom(bad.joint_scenes[3].simulated_trajectories[0])
        bad.joint_scenes[3].simulated_trajectories[-1].object_id = 4242
    elif kind == "step_count":
        del bad.joint_scenes[0].simulated_trajectories[1].center_z[79]
    elif kind == "non_finite":
        bad.joint_scenes[7].simulated_trajectories[2].heading[40] = float("nan")
    return _tar(path, [(name, _shard([good[0], bad] + good[2:]))])


DEFECTS = ["not_gzip", "archive_truncated", "shard_name", "shard_numbering", "shard_parse", "metadata_missing",
           "metadata_placeholder", "metadata_closed_loop", "metadata_inconsistent", "scenario_missing",
           "scenario_duplicate", "scenario_unknown", "rollout_count", "missing_sim_agent", "extra_object",
           "step_count", "non_finite"]


@pytest.mark.parametrize("kind", DEFECTS)
def test_validate_catches_each_defect_with_a_fix(setup, tmp_path, kind):  # noqa: F811
    root, data, files = setup
    archive = _defect(kind, setup, tmp_path)
    report = validate_archive(archive, data, progress=False)
    assert not report.ok
    found = [p for p in report.errors if p.kind == kind]
    assert found, report.format()
    assert all(p.fix for p in found)
    if kind in ("missing_sim_agent", "extra_object", "step_count", "non_finite", "rollout_count"):
        assert "scenario t1" in found[0].where  # names the scenario (and object where there is one)
    if kind in ("missing_sim_agent", "non_finite"):
        assert "object" in found[0].where
    assert niva_main(["validate-submission", str(archive), "--data", data, "--quiet"]) == 1


def test_placeholders_only_warn_in_a_dry_run(setup, tmp_path):  # noqa: F811
    root, data, files = setup
    archive = _tar(tmp_path / "p.tar.gz", [("submission.binproto-00000-of-00001",
                                            _shard([read_scenario_rollouts(f) for f in files], authors=["CHANGE-ME"]))])
    assert not validate_archive(archive, data, progress=False).ok
    report = validate_archive(archive, data, allow_placeholders=True, progress=False)
    assert report.ok and [p.kind for p in report.warnings] == ["metadata_placeholder"]


def test_package_refuses_non_submission_rollouts(setup, tmp_path):  # noqa: F811
    root, data, files = setup
    run_rollouts("constant-velocity", data, tmp_path / "few", num_rollouts=4, progress=False)
    with pytest.raises(ValueError, match="4 joint scenes"):
        package_submission(list_rollout_files(tmp_path / "few" / "rollouts"), tmp_path / "x.tar.gz", META,
                           progress=False)
    assert not list(tmp_path.glob("*.tar.gz")) and not list(tmp_path.glob(".*tmp*"))  # nothing half-written


def test_package_cli_reads_metadata_and_the_runs_parameter_count(setup, tmp_path):  # noqa: F811
    root, data, files = setup
    meta = tmp_path / "m.yaml"
    meta.write_text("account_name: me@lab.org\nunique_method_name: 'x {policy}'\nauthors: [A]\naffiliation: L\n"
                    "description: d\nmethod_link: https://x\nnum_model_parameters: auto\nuses_lidar_data: false\n"
                    "uses_camera_data: false\nuses_public_model_pretraining: false\n"
                    "acknowledge_complies_with_closed_loop_requirement: true\n")
    out = tmp_path / "cli.tar.gz"
    assert niva_main(["package", "--rollouts", str(root / "cv"), "--out", str(out), "--metadata", str(meta),
                      "--policy", "constant-velocity", "--quiet"]) == 0
    with tarfile.open(out) as tar:
        shard = parse_shard(tar.extractfile(tar.getnames()[0]).read())
    assert shard.unique_method_name == "x constant-velocity" and shard.num_model_parameters == "0"
    assert np.isfinite(shard.scenario_rollouts[0].joint_scenes[0].simulated_trajectories[0].center_x).all()


def test_submit_test_dry_run_on_synthetic_layout(tmp_path, monkeypatch):
    """`make submit-test` end to end (scoring skipped: that is the official engine's minute, tested elsewhere)."""
    protos = [two_lane_scenario(f"z{k}", num_agents=3, seed=k) for k in range(3)]
    write_records(tmp_path / "data/synth/testing/testing.tfrecord-00000-of-00001",
                  [history_only(p).SerializeToString() for p in protos])
    monkeypatch.chdir(tmp_path)
    metadata = str(Path(__file__).resolve().parents[2] / "configs" / "submission.yaml")
    args = ["submit-test", "--policy", "constant-velocity", "--metadata", metadata, "--config", "2024",
            "--rollouts", "32", "--workers", "1", "--out", "subs", "--no-score", "--quiet"]
    assert niva_main(args) == 0
    report = validate_archive(tmp_path / "subs" / "constant-velocity.tar.gz", "data/synth/testing/*",
                              allow_placeholders=True, progress=False)
    assert report.ok and report.num_scenarios == 3
    assert niva_main(args + ["--max-scenarios", "2"]) == 0  # resumes: nothing new to simulate
    assert niva_main([a if a != "constant-velocity" else "log-replay" for a in args]) == 2  # not closed-loop
    assert niva_main([a if a != "32" else "8" for a in args]) == 2  # a submission needs 32 rollouts


def test_group_by_budget_closes_groups_at_the_budget_and_isolates_oversized_items():
    from niva.grouping import group_by_budget

    assert group_by_budget([4, 4, 4, 10, 1, 1], 8) == [[0, 1], [2], [3], [4, 5]]
    assert group_by_budget([], 8) == []
    from niva.wosac.submission_archive import plan_shards

    assert plan_shards([5, 5, 5], 30) == [[0, 1], [2]]  # each record costs its size + 10 bytes of framing
