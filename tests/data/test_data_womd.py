"""Streaming Scenario reading: globs, WOMD layout, GZIP, corrupt / truncated / empty files, --skip-corrupt."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
from data_fixtures import write_shard
from scenario_builder import full_scenario, history_only_scenario, minimal_scenario

from niva.data.tfrecord import CorruptRecordError, write_records
from niva.data.womd import ScenarioParseError, expand_paths, iter_file_scenarios, read_scenarios, split_glob


@pytest.fixture()
def shards(tmp_path):
    a = write_shard(tmp_path / "training.tfrecord-00000-of-00002", [full_scenario("s0"), minimal_scenario("s1")])
    b = write_shard(tmp_path / "training.tfrecord-00001-of-00002", [history_only_scenario("s2")], compress=True)
    return a, b


def test_reads_plain_and_gzip_shards_in_order(shards, tmp_path):
    got = list(read_scenarios(str(tmp_path / "*.tfrecord-*")))
    assert [s.scenario_id for s in got] == ["s0", "s1", "s2"]
    assert got[0].SerializeToString() == full_scenario("s0").SerializeToString()
    assert open(shards[1], "rb").read(2) == b"\x1f\x8b"  # really GZIP
    assert len(got[2].tracks[0].states) == 11


def test_expand_paths(shards, tmp_path):
    a, b = shards
    assert expand_paths(tmp_path) == [a, b]  # a directory: its *.tfrecord* files
    assert expand_paths([str(b), str(tmp_path / "*")]) == [b, a]  # order kept, duplicates dropped
    assert expand_paths(f"{b},{a}") == [b, a]  # comma-separated, as --data accepts
    with pytest.raises(FileNotFoundError, match="no files match"):
        expand_paths(str(tmp_path / "nothing-*.tfrecord"))
    with pytest.raises(FileNotFoundError, match="no such file"):
        expand_paths(tmp_path / "missing.tfrecord")


def test_split_glob_matches_womd_layout(tmp_path):
    shard = write_shard(tmp_path / "validation" / "validation.tfrecord-00000-of-00150", [minimal_scenario("v")])
    write_shard(tmp_path / "testing" / "testing.tfrecord-00000-of-00150", [history_only_scenario("t")])
    assert expand_paths(split_glob(tmp_path, "validation")) == [shard]
    assert split_glob(tmp_path, "val") == split_glob(tmp_path, "validation")
    assert [s.scenario_id for s in read_scenarios(split_glob(tmp_path, "test"))] == ["t"]
    with pytest.raises(ValueError, match="unknown split"):
        split_glob(tmp_path, "dev")


def _corrupt_second_record(path):
    data = bytearray(open(path, "rb").read())
    first_len = int.from_bytes(data[:8], "little")
    second_payload = 12 + first_len + 4 + 12
    data[second_payload + 5] ^= 0xFF
    open(path, "wb").write(bytes(data))


def test_bad_crc_names_file_and_record(tmp_path):
    path = write_shard(tmp_path / "x.tfrecord", [minimal_scenario("a"), minimal_scenario("b"), minimal_scenario("c")])
    _corrupt_second_record(path)
    seen = []
    with pytest.raises(CorruptRecordError) as info:
        for s in read_scenarios(path):
            seen.append(s.scenario_id)
    assert seen == ["a"] and info.value.record_index == 1 and str(path) in str(info.value)
    assert "checksum" in info.value.reason
    skipped = []
    # a payload checksum error leaves the framing intact: only that record is skipped
    assert [s.scenario_id for s in read_scenarios(path, skip_corrupt=True, on_skip=skipped.append)] == ["a", "c"]
    assert len(skipped) == 1 and skipped[0].record_index == 1 and skipped[0].bytes_lost is None


def test_truncated_file(tmp_path):
    path = write_shard(tmp_path / "t.tfrecord", [minimal_scenario("a"), minimal_scenario("b")])
    os.truncate(path, os.path.getsize(path) - 10)
    with pytest.raises(CorruptRecordError, match=r"record 1: truncated"):
        list(read_scenarios(path))
    assert [s.scenario_id for s in read_scenarios(path, skip_corrupt=True)] == ["a"]


def test_truncated_gzip_file(tmp_path):
    path = write_shard(tmp_path / "g.tfrecord", [minimal_scenario(str(i)) for i in range(3)], compress=True)
    os.truncate(path, os.path.getsize(path) // 2)
    with pytest.raises(CorruptRecordError, match=str(path)):
        list(read_scenarios(path))


def test_framed_payload_that_is_not_a_scenario(tmp_path):
    path = tmp_path / "p.tfrecord"
    write_records(path, [minimal_scenario("a").SerializeToString(), b"garbage-not-a-proto",
                         minimal_scenario("c").SerializeToString()])
    with pytest.raises(ScenarioParseError, match=r"record 1: not a Scenario"):
        list(read_scenarios(path))
    assert [s.scenario_id for s in read_scenarios(path, skip_corrupt=True)] == ["a", "c"]  # framing intact


def test_empty_file_has_no_scenarios(tmp_path):
    path = tmp_path / "empty.tfrecord"
    path.write_bytes(b"")
    assert list(iter_file_scenarios(path)) == []


def test_not_a_tfrecord_file(tmp_path):
    path = tmp_path / "notes.tfrecord"
    path.write_text("this is a text file, not a TFRecord shard\n")
    with pytest.raises(CorruptRecordError, match="record 0"):
        list(read_scenarios(path))


def test_data_layer_never_imports_tensorflow():
    code = ("import sys, niva.data.womd, niva.data.scenario, niva.data.cache, niva.jobs.inspect, niva.cli.inspect, "
            "niva.jobs.preprocess, niva.cli.preprocess; assert 'tensorflow' not in sys.modules, 'TF imported'")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_errors_survive_pickling():  # they cross from preprocessing worker processes
    import pickle

    from niva.data.scenario import ScenarioFormatError

    for err in (CorruptRecordError("/x.tfrecord", 3, "bad"), ScenarioParseError("/y", 1, "no"),
                ScenarioFormatError("s", "tracks", "why")):
        clone = pickle.loads(pickle.dumps(err))
        assert type(clone) is type(err) and str(clone) == str(err)
