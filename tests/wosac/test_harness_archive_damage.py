"""Issue 15: damaged gzip endings, packaging checks shared with validation, and one-line CLI errors of package /
validate-submission.

A tar.gz whose last bytes are cut or whose gzip trailer (CRC-32, length) is wrong used to pass validation, because
``tarfile`` stops at the tar end marker; ``niva package`` packed NaN rollouts that only the validator noticed.
"""

from __future__ import annotations

import gzip
import io
import shutil
import tarfile
from pathlib import Path

import pytest
from harness_fixtures import META, setup  # noqa: F401  (setup: the module-scoped rollouts fixture)
from waymo_open_dataset.protos import sim_agents_submission_pb2 as pb

from niva.cli import main as niva_main
from niva.jobs.rollout_writer import run_rollouts
from niva.wosac.submission import SubmissionError, list_rollout_files, read_scenario_rollouts
from niva.wosac.submission_archive import package_submission
from niva.wosac.submission_metadata import MetadataError, metadata_path
from niva.wosac.validate import validate_archive

GOOD_META = ("account_name: me@lab.org\nunique_method_name: m\nauthors: [A]\naffiliation: L\ndescription: d\n"
             "method_link: https://x\nnum_model_parameters: 0\nuses_lidar_data: false\nuses_camera_data: false\n"
             "uses_public_model_pretraining: false\nacknowledge_complies_with_closed_loop_requirement: true\n")


@pytest.fixture(scope="module")
def good_archive(setup, tmp_path_factory) -> Path:  # noqa: F811
    root, data, files = setup
    return package_submission(files, tmp_path_factory.mktemp("good") / "good.tar.gz", META, progress=False).archive


def _flip(data: bytes, index: int) -> bytes:
    out = bytearray(data)
    out[index] ^= 0xFF
    return bytes(out)


# name -> (damage, the problem kind): cuts inside the 8-byte trailer, just before it, inside the deflate end; a
# wrong CRC-32 byte, a wrong length (ISIZE) byte.
DAMAGES = {
    "cut_1": (lambda b: b[:-1], "archive_truncated"),
    "cut_8": (lambda b: b[:-8], "archive_truncated"),
    "cut_9": (lambda b: b[:-9], "archive_truncated"),
    "cut_20": (lambda b: b[:-20], "archive_truncated"),
    "crc_byte": (lambda b: _flip(b, -6), "archive_corrupt"),
    "length_byte": (lambda b: _flip(b, -1), "archive_corrupt"),
}


@pytest.mark.parametrize("damage", list(DAMAGES))
def test_damaged_gzip_ending_is_invalid(setup, good_archive, tmp_path, damage):  # noqa: F811
    root, data, files = setup
    make, kind = DAMAGES[damage]
    bad = tmp_path / "bad.tar.gz"
    bad.write_bytes(make(good_archive.read_bytes()))
    with pytest.raises((EOFError, OSError)):  # what `gzip -t` says too: the fixture really is damaged
        gzip.decompress(bad.read_bytes())
    report = validate_archive(bad, data, progress=False)
    assert [p.kind for p in report.errors] == [kind], report.format()  # only that: every shard itself was fine
    assert "copy it again" in report.errors[0].fix and "niva package" in report.errors[0].fix
    assert niva_main(["validate-submission", str(bad), "--data", data, "--quiet"]) == 1


def test_intact_archive_still_validates_with_the_trailer_checked(setup, good_archive):  # noqa: F811
    root, data, files = setup
    report = validate_archive(good_archive, data, progress=False)
    assert report.ok and report.num_scenarios == 4, report.format()


def test_extra_non_shard_file_gives_only_the_shard_name_problem(setup, good_archive, tmp_path):  # noqa: F811
    root, data, files = setup
    out = tmp_path / "readme.tar.gz"
    with tarfile.open(good_archive) as src, tarfile.open(out, "w:gz") as dst:
        for member in src:
            dst.addfile(member, src.extractfile(member))
        text = b"This archive holds our WOSAC submission.\n"
        info = tarfile.TarInfo("README.txt")
        info.size = len(text)
        dst.addfile(info, io.BytesIO(text))
    report = validate_archive(out, data, progress=False)
    assert [(p.kind, p.where) for p in report.errors] == [("shard_name", "shard README.txt")], report.format()
    assert report.num_shards == 1 and report.num_scenarios == 4  # not counted as a shard
    assert "remove it" in report.errors[0].fix


def _nan_rollouts(files: list[Path], dst: Path) -> tuple[Path, str, int]:
    """A copy of the rollout folder with one NaN heading; returns (that file, its scenario, the object)."""
    dst.mkdir()
    for f in files:
        shutil.copy(f, dst / f.name)
    target = dst / files[1].name
    proto = read_scenario_rollouts(target)
    st = proto.joint_scenes[7].simulated_trajectories[1]
    st.heading[40] = float("nan")
    target.write_bytes(proto.SerializeToString())
    return target, proto.scenario_id, st.object_id


def test_package_refuses_nan_rollouts_naming_file_scenario_object_field(setup, tmp_path, capsys):  # noqa: F811
    root, data, files = setup
    target, sid, oid = _nan_rollouts(files, tmp_path / "rollouts")
    with pytest.raises(SubmissionError) as err:
        package_submission(list_rollout_files(tmp_path / "rollouts"), tmp_path / "x.tar.gz", META, progress=False)
    message = str(err.value)
    assert err.value.scenario_id == sid and err.value.object_id == oid
    for needle in (str(target), f"scenario {sid}", f"object {oid}", "non-finite heading", "joint scene 7",
                   "future step 40"):
        assert needle in message
    assert not list(tmp_path.glob("*.tar.gz")) and not list(tmp_path.glob(".*tmp"))  # nothing half-written
    meta = tmp_path / "m.yaml"
    meta.write_text(GOOD_META)
    capsys.readouterr()
    rc = niva_main(["package", "--rollouts", str(tmp_path / "rollouts"), "--out", str(tmp_path / "x.tar.gz"),
                    "--metadata", str(meta), "--quiet"])
    err_lines = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err_lines) == 1 and err_lines[0].startswith("niva package: error: ")
    assert "non-finite heading" in err_lines[0] and str(target) in err_lines[0]


def _package_cli(capsys, *args: str) -> tuple[int, list[str]]:
    capsys.readouterr()
    rc = niva_main(["package", *args, "--quiet"])
    return rc, capsys.readouterr().err.strip().splitlines()


def test_package_errors_are_one_line_exit_2(setup, tmp_path, capsys):  # noqa: F811
    root, data, files = setup
    meta = tmp_path / "m.yaml"
    meta.write_text(GOOD_META)
    run_rollouts("constant-velocity", data, tmp_path / "eight", num_rollouts=8, progress=False)
    rc, err = _package_cli(capsys, "--rollouts", str(tmp_path / "eight"), "--out", str(tmp_path / "a.tar.gz"),
                           "--metadata", str(meta))
    assert rc == 2 and len(err) == 1 and "8 joint scenes, expected 32" in err[0], err
    placeholder = tmp_path / "p.yaml"
    placeholder.write_text(GOOD_META.replace("affiliation: L", "affiliation: CHANGE-ME"))
    rc, err = _package_cli(capsys, "--rollouts", str(root / "cv"), "--out", str(tmp_path / "a.tar.gz"),
                           "--metadata", str(placeholder))
    assert rc == 2 and len(err) == 1 and "affiliation" in err[0] and "CHANGE-ME" in err[0], err
    with pytest.raises(SystemExit) as exit_:  # argparse's usage error, not a traceback from package_submission
        _package_cli(capsys, "--rollouts", str(root / "cv"), "--out", str(tmp_path / "a.tar.gz"),
                     "--max-shard-mb", "4096")
    assert exit_.value.code == 2 and "--max-shard-mb: must be under 2048" in capsys.readouterr().err
    assert not (tmp_path / "a.tar.gz").exists()


@pytest.mark.parametrize("folder", ["empty", "missing"])
def test_package_without_rollouts_says_so_before_the_metadata(tmp_path, capsys, folder):
    rollouts = tmp_path / folder
    if folder == "empty":
        rollouts.mkdir()
    rc, err = _package_cli(capsys, "--rollouts", str(rollouts), "--out", str(tmp_path / "a.tar.gz"))
    assert rc == 2 and len(err) == 1, err
    assert f"no rollout files in {rollouts}" in err[0] and "niva rollout" in err[0]
    assert "num_model_parameters" not in err[0]


def test_package_default_metadata_outside_the_repo_root(setup, tmp_path, monkeypatch, capsys):  # noqa: F811
    root, data, files = setup
    monkeypatch.chdir(tmp_path)  # no configs/submission.yaml here: the repository's is used
    rc, err = _package_cli(capsys, "--rollouts", str(root / "cv"), "--out", "a.tar.gz", "--allow-placeholders")
    assert rc == 0 and (tmp_path / "a.tar.gz").is_file(), err
    import niva

    monkeypatch.setattr(niva, "__file__", str(tmp_path / "site" / "niva" / "__init__.py"))  # an installed copy
    with pytest.raises(MetadataError) as exc:
        metadata_path(None)
    assert str(tmp_path / "configs" / "submission.yaml") in str(exc.value)
    assert str(tmp_path / "site" / "configs" / "submission.yaml") in str(exc.value) and "--metadata" in str(exc.value)


def test_validate_bad_data_is_one_line_exit_2(setup, good_archive, tmp_path, capsys):  # noqa: F811
    root, data, files = setup
    capsys.readouterr()
    pattern = str(tmp_path / "nothing" / "*.tfrecord-*")
    assert niva_main(["validate-submission", str(good_archive), "--data", pattern, "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and pattern in err[0], err
    shard = next(Path(data).parent.glob("*.tfrecord-*"))
    corrupt = tmp_path / "testing.tfrecord-00000-of-00001"
    corrupt.write_bytes(shard.read_bytes()[:300])
    assert niva_main(["validate-submission", str(good_archive), "--data", str(corrupt), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(corrupt) in err[0] and "record 0" in err[0], err


def test_misnamed_real_shard_is_still_checked(setup, tmp_path):  # noqa: F811
    """A shard the server's pattern accepts but ours does not (no numbering) is named and still read."""
    root, data, files = setup
    sub = pb.SimAgentsChallengeSubmission(submission_type=pb.SimAgentsChallengeSubmission.SIM_AGENTS_SUBMISSION,
                                          **META.to_proto_fields())
    sub.scenario_rollouts.extend(read_scenario_rollouts(f) for f in files)
    payload = sub.SerializeToString()
    out = tmp_path / "plain.tar.gz"
    with tarfile.open(out, "w:gz") as tar:
        info = tarfile.TarInfo("submission.binproto")
        info.size = len(payload)
        tar.addfile(info, io.BytesIO(payload))
    report = validate_archive(out, data, progress=False)
    assert [p.kind for p in report.errors] == ["shard_name"] and report.num_scenarios == 4, report.format()
