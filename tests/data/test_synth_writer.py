"""The `niva synth` data set: WOMD layout and shard names, same bytes whatever the workers, resume, hidden futures."""

from __future__ import annotations

import json

import pandas as pd
import pytest
from waymo_open_dataset.protos import scenario_pb2

from niva.cli import main
from niva.data.synth.writer import ManifestMismatchError, write_dataset
from niva.data.tfrecord import iter_records

COUNTS = {"training": 5, "validation": 2, "testing": 2}
OPTIONS = {"num_agents": 8, "small_map": True}


def _write(out, workers=1, counts=COUNTS):
    return write_dataset(out, counts, seed=3, profile="tiny", options=OPTIONS, workers=workers, progress=False,
                         scenarios_per_shard=2)


def _files(root):
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "one_worker"
    _write(out, workers=1)
    return out


def test_womd_layout_and_shard_names(dataset):
    names = sorted(_files(dataset))
    assert [n for n in names if n.startswith("training/")] == [
        f"training/training.tfrecord-0000{k}-of-00003" for k in range(3)]
    assert "validation/validation.tfrecord-00000-of-00001" in names
    assert "testing/testing.tfrecord-00000-of-00001" in names
    assert "testing_hidden/testing.tfrecord-00000-of-00001" in names
    for split in ("training", "validation", "testing"):
        assert f"latents/{split}.parquet" in names
    manifest = json.loads((dataset / "manifest.json").read_text())
    assert manifest["counts"] == COUNTS and manifest["seed"] == 3 and manifest["generator_version"]
    n_train = sum(1 for f in (dataset / "training").iterdir() for _ in iter_records(f))
    assert n_train == COUNTS["training"]


def test_same_bytes_with_two_workers(dataset, tmp_path):
    _write(tmp_path / "two", workers=2)
    assert _files(tmp_path / "two") == _files(dataset)


def test_test_split_has_history_only_and_hidden_futures_match(dataset):
    name = "testing.tfrecord-00000-of-00001"
    hist = [scenario_pb2.Scenario.FromString(b) for b in iter_records(dataset / "testing" / name)]
    full = [scenario_pb2.Scenario.FromString(b) for b in iter_records(dataset / "testing_hidden" / name)]
    assert len(hist) == len(full) == COUNTS["testing"]
    for h, f in zip(hist, full):
        assert h.scenario_id == f.scenario_id
        assert len(h.timestamps_seconds) == 11 and len(f.timestamps_seconds) == 91
        for th, tf in zip(h.tracks, f.tracks):
            assert th.id == tf.id and len(th.states) == 11 and len(tf.states) == 91
            assert list(th.states) == list(tf.states[:11])
        assert list(h.dynamic_map_states) == list(f.dynamic_map_states[:11])


def test_latents_cover_every_track(dataset):
    lat = pd.read_parquet(dataset / "latents" / "validation.parquet")
    tracks = {(sc.scenario_id, t.id)
              for b in iter_records(dataset / "validation" / "validation.tfrecord-00000-of-00001")
              for sc in [scenario_pb2.Scenario.FromString(b)] for t in sc.tracks}
    assert set(zip(lat.scenario_id, lat.object_id)) == tracks
    assert {"style", "desired_speed", "time_headway", "max_accel", "comfort_brake", "min_gap", "lateral_wander",
            "intention", "agent_type"} <= set(lat.columns)


def test_resume_regenerates_only_missing_shards(dataset, tmp_path):
    out = tmp_path / "resume"
    _write(out)
    before = _files(out)
    victim = out / "training" / "training.tfrecord-00001-of-00003"
    victim.unlink()
    kept = out / "training" / "training.tfrecord-00000-of-00003"
    mtime = kept.stat().st_mtime_ns
    manifest = _write(out)
    assert manifest["_generated_shards"] == 1
    assert kept.stat().st_mtime_ns == mtime
    assert _files(out) == before


def test_other_parameters_refuse_to_mix(dataset, tmp_path):
    out = tmp_path / "mix"
    _write(out, counts={"training": 1, "validation": 1, "testing": 1})
    with pytest.raises(ManifestMismatchError, match="manifest.json"):
        write_dataset(out, {"training": 1, "validation": 1, "testing": 1}, seed=4, profile="tiny", options=OPTIONS,
                      progress=False)
    manifest = write_dataset(out, {"training": 1, "validation": 1, "testing": 1}, seed=4, profile="tiny",
                             options=OPTIONS, progress=False, overwrite=True)
    assert manifest["seed"] == 4 and manifest["_generated_shards"] == 3


def test_cli_counts_override_profile(tmp_path, capsys):
    rc = main(["synth", "--out", str(tmp_path / "cli"), "--profile", "tiny", "--train", "1", "--val", "1",
               "--test", "0", "--no-progress"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["counts"] == {"training": 1, "validation": 1}
    assert not (tmp_path / "cli" / "testing").exists()
