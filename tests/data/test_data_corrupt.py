"""--skip-corrupt keeps every intact record: payload / length checksum errors, resync, truncation, invalid scenarios.

Issue 15: a payload CRC error used to drop the rest of the file; an empty record passed as a scenario.
"""

from __future__ import annotations

import gzip
import json
import os
import pickle

import pytest
from data_fixtures import write_shard
from scenario_builder import minimal_scenario

from niva.cli import main
from niva.data import tfrecord
from niva.data.cache import preprocess
from niva.data.tfrecord import CorruptRecordError, SkipTally, encode_record, iter_indexed_records, write_records
from niva.data.womd import InvalidScenarioError, iter_indexed_scenarios, iter_scenario_arrays

IDS = [f"s{i}" for i in range(8)]


def _payloads() -> list[bytes]:
    return [minimal_scenario(sid).SerializeToString() for sid in IDS]


def _frame_start(payloads: list[bytes], index: int) -> int:
    return sum(len(encode_record(p)) for p in payloads[:index])


def _write(path, data: bytes, compress: bool):
    path.write_bytes(gzip.compress(data, mtime=0) if compress else data)
    return path


def _shard(tmp_path, damage, compress: bool = False):
    """An 8-record shard, ``damage(bytearray, payloads)`` applied to its plain bytes (then GZIP'd if asked)."""
    payloads = _payloads()
    data = bytearray(b"".join(encode_record(p) for p in payloads))
    damage(data, payloads)
    return _write(tmp_path / ("d.tfrecord.gz" if compress else "d.tfrecord"), bytes(data), compress), payloads


def _flip_payload_byte(data, payloads, index=2):
    data[_frame_start(payloads, index) + 12 + 20] ^= 0xFF


def _flip_length_byte(data, payloads, index=2):
    data[_frame_start(payloads, index) + 1] ^= 0x01  # the length's CRC no longer matches


def _read(path):
    tally = SkipTally()
    ids = [(i, a.scenario_id) for i, a in iter_scenario_arrays(path, True, tally)]
    return ids, tally


@pytest.mark.parametrize("compress", [False, True])
def test_payload_crc_error_skips_that_record_only(tmp_path, compress, caplog):
    path, _ = _shard(tmp_path, _flip_payload_byte, compress)
    with pytest.raises(CorruptRecordError, match=r"record 2: payload checksum mismatch"):
        list(iter_scenario_arrays(path))
    ids, tally = _read(path)
    assert [sid for _, sid in ids] == [s for s in IDS if s != "s2"]
    assert [i for i, _ in ids] == [0, 1, 3, 4, 5, 6, 7]  # the framing is intact: indices stay true
    assert (tally.records, tally.regions, tally.bytes_lost) == (1, 0, 0)
    assert tally.describe() == "skipped 1 corrupt record(s)"
    assert "skipping corrupt record" in caplog.text and "the rest of the file" not in caplog.text


@pytest.mark.parametrize("compress", [False, True])
def test_length_crc_error_resynchronises_on_the_next_header(tmp_path, compress):
    path, payloads = _shard(tmp_path, _flip_length_byte, compress)
    with pytest.raises(CorruptRecordError, match=r"record 2: length checksum mismatch"):
        list(iter_scenario_arrays(path))
    ids, tally = _read(path)
    assert [sid for _, sid in ids] == [s for s in IDS if s != "s2"]
    lost = len(encode_record(payloads[2]))  # exactly record 2's frame
    assert (tally.records, tally.regions, tally.bytes_lost) == (0, 1, lost)
    start = _frame_start(payloads, 2)
    unit = " (uncompressed)" if compress else ""
    expected = (f"{path}: record 2: length checksum mismatch (not a TFRecord file, or corrupt) at byte {start}{unit}: "
                f"lost {lost} bytes, resynchronised at byte {start + lost}{unit}")
    assert tally.messages == [expected]
    assert tally.describe() == f"lost {lost} bytes in 1 damaged region(s)"


def test_resync_across_search_windows(tmp_path, monkeypatch):
    """Garbage inserted between records, found with a search window far smaller than the garbage."""
    monkeypatch.setattr(tfrecord, "_SEARCH_WINDOW", 64)
    junk = bytes(range(256)) * 4 + b"\0" * 100  # includes zero runs: plausible lengths that fail the CRC

    def insert(data, payloads):
        data[_frame_start(payloads, 5):_frame_start(payloads, 5)] = junk

    for compress in (False, True):
        path, _ = _shard(tmp_path, insert, compress)
        ids, tally = _read(path)
        assert [sid for _, sid in ids] == IDS  # nothing but the junk is lost
        assert (tally.regions, tally.bytes_lost) == (1, len(junk))


@pytest.mark.parametrize("compress", [False, True])
def test_truncated_tail_says_how_many_bytes_are_lost(tmp_path, compress):
    payloads = _payloads()
    data = b"".join(encode_record(p) for p in payloads)
    cut = _frame_start(payloads, 7) + 30
    path = _write(tmp_path / "t.tfrecord", data[:cut], compress)
    with pytest.raises(CorruptRecordError, match=r"record 7: truncated record .*the last 30 bytes of the file"):
        list(iter_scenario_arrays(path))
    ids, tally = _read(path)
    assert [sid for _, sid in ids] == IDS[:7] and (tally.records, tally.regions, tally.bytes_lost) == (0, 1, 30)


def test_truncated_header_and_not_a_tfrecord_file(tmp_path):
    payloads = _payloads()[:2]
    path = _write(tmp_path / "h.tfrecord", b"".join(encode_record(p) for p in payloads) + b"\1\2\3", False)
    ids, tally = _read(path)
    assert len(ids) == 2 and tally.bytes_lost == 3 and "truncated header (3 of 12 bytes)" in tally.messages[0]
    text = tmp_path / "notes.tfrecord"
    text.write_text("this is a text file, not a TFRecord shard\n" * 50)
    ids, tally = _read(text)
    assert ids == [] and tally.regions == 1 and tally.bytes_lost == text.stat().st_size
    assert "no valid record after it" in tally.messages[0]


def test_broken_gzip_stream_keeps_what_was_decompressed(tmp_path):
    payloads = _payloads()
    raw = b"".join(encode_record(p) for p in payloads)
    packed = gzip.compress(raw, mtime=0)
    path = tmp_path / "g.tfrecord"
    path.write_bytes(packed[: len(packed) - 40])  # cut the stream near its end
    seen = []
    for index, _ in iter_indexed_records(path, on_corrupt=seen.append):
        assert index < 8
    assert len(seen) == 1 and seen[0].is_damaged_region and "unreadable compressed stream" in seen[0].reason
    with pytest.raises(CorruptRecordError, match="unreadable compressed stream"):
        list(iter_indexed_records(path))


def test_intact_files_read_as_before(tmp_path):
    payloads = _payloads()
    for compress in (False, True):
        path = tmp_path / f"ok{compress}.tfrecord"
        write_records(path, payloads, compress=compress)
        reported = []
        assert [p for _, p in iter_indexed_records(path, on_corrupt=reported.append)] == payloads
        assert reported == []
    multi = tmp_path / "multi.tfrecord"  # two GZIP members plus zero padding, as gzip.GzipFile accepts
    multi.write_bytes(gzip.compress(encode_record(payloads[0])) + gzip.compress(encode_record(payloads[1])) + b"\0" * 8)
    assert [p for _, p in iter_indexed_records(multi)] == payloads[:2]


def _with_records(tmp_path, records: list[bytes]):
    path = tmp_path / "v.tfrecord"
    write_records(path, records)
    return path


def test_empty_record_is_an_invalid_scenario(tmp_path, capsys):
    good = _payloads()
    path = _with_records(tmp_path, [good[0], b"", good[1]])
    assert [i for i, _ in iter_indexed_scenarios(path)] == [0, 1, 2]  # it parses (as an empty Scenario) ...
    with pytest.raises(InvalidScenarioError) as info:  # ... but is no scenario
        list(iter_scenario_arrays(path))
    assert str(info.value) == (f"{path}: record 1: scenario '': field scenario_id: empty (an empty record, or not a "
                               f"WOMD Scenario)")
    assert isinstance(info.value, CorruptRecordError) and info.value.bytes_lost is None
    assert main(["inspect", str(path)]) == 2
    err = capsys.readouterr().err
    assert err == (f"niva inspect: error: {info.value} (rerun with --skip-corrupt to skip it) "
                   f"(--debug for the traceback)\n")
    assert main(["inspect", "--json", "--skip-corrupt", str(path)]) == 0
    captured = capsys.readouterr()
    assert [json.loads(x)["record_index"] for x in captured.out.splitlines()] == [0, 2]
    assert captured.err == "niva inspect: skipped 1 corrupt record(s)\n"
    with pytest.raises(InvalidScenarioError, match="record 1"):
        preprocess([path], tmp_path / "c", progress=False)
    manifest = preprocess([path], tmp_path / "c", skip_corrupt=True, progress=False)
    assert manifest["num_scenarios"] == 2 and manifest["num_skipped_records"] == 1


def test_read_time_checks_name_the_field(tmp_path):
    steps = minimal_scenario("short", num_steps=30)
    now = minimal_scenario("now")
    now.current_time_index = 5
    none = minimal_scenario("none", num_tracks=0)
    path = _with_records(tmp_path, [s.SerializeToString() for s in (steps, now, none)])
    tally = SkipTally()
    assert list(iter_scenario_arrays(path, True, tally)) == []
    assert [m.split(": field ")[1] for m in tally.messages] == [
        "timestamps_seconds: 30 steps, expected 91 (training / validation) or 11 (testing)",
        "current_time_index: 5, expected 10", "tracks: no tracks"]


def _no_sim_agents():
    sc = minimal_scenario("nosim")
    for track in sc.tracks:
        track.states[10].valid = False
    return sc


def test_no_sim_agents_only_matters_to_jobs_that_simulate(tmp_path):
    path = write_shard(tmp_path / "n.tfrecord", [minimal_scenario("a"), _no_sim_agents()])
    assert [a.scenario_id for _, a in iter_scenario_arrays(path)] == ["a", "nosim"]  # inspect, preprocess
    with pytest.raises(InvalidScenarioError) as info:
        list(iter_scenario_arrays(path, require_sim_agents=True))
    assert str(info.value) == (f"{path}: record 1: scenario 'nosim': field tracks[*].states[10].valid: no track is "
                               f"valid at step 10: no agent to simulate")


def test_rollout_skips_and_counts(tmp_path, capsys):
    path, _ = _shard(tmp_path, _flip_payload_byte)
    out = tmp_path / "out"
    base = ["rollout", "--policy", "constant-velocity", "--data", str(path), "--out", str(out), "--rollouts", "2",
            "--quiet"]
    assert main(base) == 2
    err = capsys.readouterr().err
    assert f"{path}: record 2: payload checksum mismatch (rerun with --skip-corrupt to skip it)" in err
    assert main(base + ["--skip-corrupt"]) == 0
    captured = capsys.readouterr()
    assert "rollouts: 7 simulated" in captured.out and "niva rollout: skipped 1 corrupt record(s)" in captured.err
    nosim = write_shard(tmp_path / "n.tfrecord", [_no_sim_agents()])
    assert main(base[:4] + [str(nosim)] + base[5:6] + [str(tmp_path / "o2")] + base[7:]) == 2
    assert "record 0: scenario 'nosim': field tracks[*].states[10].valid" in capsys.readouterr().err


def test_preprocess_keeps_the_good_records(tmp_path, capsys):
    path, payloads = _shard(tmp_path, _flip_length_byte)
    args = ["preprocess", "--data", str(path), "--out", str(tmp_path / "c"), "--no-progress", "--workers", "1"]
    assert main(args) == 2
    assert "rerun with --skip-corrupt" in capsys.readouterr().err
    assert main(args + ["--skip-corrupt"]) == 0
    lost = len(encode_record(payloads[2]))
    assert (f"7 scenarios in 1 shards (0 already complete, 0 corrupt skipped; lost {lost} bytes in 1 damaged "
            f"region(s))") in capsys.readouterr().out


def test_evaluate_has_skip_corrupt(tmp_path, capsys):
    path, _ = _shard(tmp_path, _flip_payload_byte)
    (tmp_path / "rollouts").mkdir()
    args = ["evaluate", "--rollouts", str(tmp_path / "rollouts"), "--data", str(path), "--out", str(tmp_path / "r"),
            "--no-progress", "--workers", "1"]
    assert main(args) == 2
    assert "record 2: payload checksum mismatch (rerun with --skip-corrupt to skip it)" in capsys.readouterr().err
    assert main(args + ["--skip-corrupt"]) == 2  # the data is read past the bad record; nothing has rollouts
    err = capsys.readouterr().err
    assert "7 scenarios without rollouts" in err and "checksum" not in err


def test_region_errors_survive_pickling():
    err = CorruptRecordError("/x.tfrecord", 3, "bad", bytes_lost=812)
    clone = pickle.loads(pickle.dumps(err))
    assert clone.bytes_lost == 812 and str(clone) == str(err)
    tally = pickle.loads(pickle.dumps(SkipTally(records=1, regions=1, bytes_lost=812)))
    assert tally.describe() == "skipped 1 corrupt record(s); lost 812 bytes in 1 damaged region(s)"


def test_records_spanning_read_pieces(tmp_path, monkeypatch):
    """Records longer than the read piece (the bound on what one read holds) are joined from several pieces."""
    monkeypatch.setattr(tfrecord, "_PIECE", 4096)
    path = tmp_path / "big.tfrecord"
    payload = os.urandom(3000)
    write_records(path, [payload] * 50)
    assert sum(1 for _ in iter_indexed_records(path)) == 50
