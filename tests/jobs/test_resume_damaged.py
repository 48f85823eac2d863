"""A resumed job verifies what it skips: damaged rollout files, score lines and cache shards are redone, loudly.

Rollouts: each file's length and crc32 are in its ``_timing.jsonl`` line; files without them are parsed. Scores:
each store line carries the crc32 of its record. Cache shards: footer, header and index must fill the file's tail.
An intact resume changes nothing (the files stay byte-identical).
"""

from __future__ import annotations

import json
import logging
import math
import os
from pathlib import Path

import pytest
from harness_fixtures import rollout_bytes, write_shards

from niva.jobs.rollout_writer import run_rollouts
from niva.wosac.rollout_folder import TIMING_FILE, read_timing
from niva.wosac.scoring import RECORD_CRC, ScoreStore

KW = {"num_rollouts": 2, "progress": False, "batch_size": 2}


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    write_shards(root, num_shards=2, per_shard=2)
    return str(root / "*.tfrecord-*")


@pytest.fixture(scope="module")
def reference(tmp_path_factory, shards):
    out = tmp_path_factory.mktemp("reference")
    run_rollouts("constant-velocity", shards, out, **KW)
    return rollout_bytes(out)


def _warnings(caplog, logger="niva.wosac.rollout_folder"):
    return [r.getMessage() for r in caplog.records if r.name == logger and r.levelno == logging.WARNING]


def test_cut_rollout_file_is_redone_and_named(tmp_path, shards, reference, caplog):
    run_rollouts("constant-velocity", shards, tmp_path, **KW)
    victim = tmp_path / "rollouts" / "s0_1.binproto"
    full = victim.stat().st_size
    assert full > 5000
    os.truncate(victim, 5000)
    with caplog.at_level(logging.WARNING):
        resumed = run_rollouts("constant-velocity", shards, tmp_path, **KW)
    message = f"{victim} is damaged (5000 bytes, expected {full}): redoing it"
    assert _warnings(caplog) == [message] and resumed.damaged == [message]
    assert (resumed.simulated, resumed.skipped) == (1, 3)
    assert rollout_bytes(tmp_path) == reference  # redone byte for byte
    assert read_timing(tmp_path)["s0_1"]["bytes"] == full


def test_same_length_corruption_is_caught_by_the_checksum(tmp_path, shards, reference, caplog):
    run_rollouts("constant-velocity", shards, tmp_path, **KW)
    victim = tmp_path / "rollouts" / "s1_0.binproto"
    data = bytearray(victim.read_bytes())
    data[len(data) // 2] ^= 0xFF
    victim.write_bytes(bytes(data))
    with caplog.at_level(logging.WARNING):
        resumed = run_rollouts("constant-velocity", shards, tmp_path, **KW)
    [message] = _warnings(caplog)
    assert message.startswith(f"{victim} is damaged ({len(data)} bytes, crc32 ") and message.endswith(": redoing it")
    assert resumed.simulated == 1 and rollout_bytes(tmp_path) == reference


def test_files_without_a_checksum_are_parsed(tmp_path, shards, reference, caplog):
    """Rollouts of an older niva (no bytes/crc32 in the timing lines): intact ones are kept, a cut one is redone."""
    run_rollouts("constant-velocity", shards, tmp_path, **KW)
    timing = tmp_path / "rollouts" / TIMING_FILE
    lines = [json.loads(line) for line in timing.read_text().splitlines()]
    timing.write_text("".join(json.dumps({k: v for k, v in r.items() if k not in ("bytes", "crc32")}) + "\n"
                              for r in lines))
    victim = tmp_path / "rollouts" / "s0_0.binproto"
    size = victim.stat().st_size
    os.truncate(victim, size - 100)
    with caplog.at_level(logging.WARNING):
        resumed = run_rollouts("constant-velocity", shards, tmp_path, **KW)
    [message] = _warnings(caplog)
    assert message.startswith(f"{victim} is damaged ({size - 100} bytes, ") and message.endswith(": redoing it")
    assert (resumed.simulated, resumed.skipped) == (1, 3) and rollout_bytes(tmp_path) == reference


def test_intact_resume_changes_nothing(tmp_path, shards, reference, caplog):
    run_rollouts("constant-velocity", shards, tmp_path, **KW)
    before = {p.name: p.read_bytes() for p in (tmp_path / "rollouts").iterdir()}
    with caplog.at_level(logging.WARNING):
        resumed = run_rollouts("constant-velocity", shards, tmp_path, **KW)
    assert (resumed.simulated, resumed.skipped, resumed.damaged) == (0, 4, []) and not _warnings(caplog)
    assert {p.name: p.read_bytes() for p in (tmp_path / "rollouts").iterdir()} == before
    assert rollout_bytes(tmp_path) == reference


# ---------------------------------------------------------------------------------------------------- scores
def _record(sid: str, value: float = 0.5) -> dict:
    from niva.wosac.aggregate import METRIC_FIELDS

    rec = {"scenario_id": sid}
    rec.update({f: value for f in METRIC_FIELDS})
    rec.update(tl_guard_applied=False, tl_guard_reason=None, score_seconds=1.25, rollout_fingerprint="9:1",
               engine="official")
    return rec


def test_score_store_round_trip_keeps_records_exact(tmp_path):
    store = ScoreStore(tmp_path / "official-2024.jsonl")
    records = [_record("a", 0.1), _record("b", float("nan")), _record("c", 1 / 3)]
    for rec in records:
        store.append(dict(rec))
    store.close()
    raw = store.path.read_bytes()
    again = ScoreStore(store.path)
    assert list(again.records) == ["a", "b", "c"] and not again.damaged
    for rec in records:  # the checksum lives on the line, never in the record
        got = again.records[rec["scenario_id"]]
        assert RECORD_CRC not in got and list(got) == list(rec)
        assert all(got[k] == v or (isinstance(v, float) and math.isnan(v) and math.isnan(got[k]))
                   for k, v in rec.items())
    assert store.path.read_bytes() == raw  # an intact store is only read


def test_damaged_score_lines_are_redone_and_named(tmp_path, caplog):
    path = tmp_path / "official-2024.jsonl"
    store = ScoreStore(path)
    for sid in ("a", "b", "c", "d"):
        store.append(_record(sid))
    store.close()
    lines = path.read_bytes().split(b"\n")[:-1]
    lines[0] = lines[0].replace(b"0.5", b"0.6", 1)                  # a changed digit: still valid JSON
    lines[2] = lines[2] + b"\xff\xfe"                                # bytes that are not UTF-8
    lines[3] = lines[3][: len(lines[3]) // 2]                          # torn by a crash, no newline after it
    path.write_bytes(b"\n".join(lines))
    with caplog.at_level(logging.WARNING):
        store = ScoreStore(path)
    assert list(store.records) == ["b"]
    warned = _warnings(caplog, "niva.wosac.scoring")
    assert warned == store.damaged and len(warned) == 3
    assert warned[0].startswith(f"{path} line 1 is damaged (crc32 ") and warned[0].endswith("redoing scenario a")
    assert warned[1] == f"{path} line 3 is damaged (not JSON): redoing scenario c"
    assert warned[2] == f"{path} line 4 is damaged (not JSON): redoing scenario d"
    store.append(_record("d"))  # the redo lands on a line of its own
    store.close()
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        again = ScoreStore(path)
    assert list(again.records) == ["b", "d"] and not _warnings(caplog, "niva.wosac.scoring")


def test_old_store_lines_without_checksum_are_checked_for_their_fields(tmp_path, caplog):
    path = tmp_path / "fast-2024.jsonl"
    good, partial = _record("a"), _record("b")
    del partial["metametric"]
    path.write_text(json.dumps(good) + "\n" + json.dumps(partial) + "\n")
    with caplog.at_level(logging.WARNING):
        store = ScoreStore(path)
    assert list(store.records) == ["a"] and store.records["a"] == good
    assert store.damaged == [(f"{path} line 2 is damaged (1 metric field(s) missing or not numbers, e.g. "
                              "metametric): redoing scenario b")]


def test_scoring_resume_redoes_only_the_damaged_line(tmp_path, caplog):
    """End to end with the fast engine (no TensorFlow): an intact rerun re-scores nothing and rewrites nothing; a
    torn line is re-scored (only it), with the same result as the first time."""
    from data_fixtures import write_shard
    from scenario_builder import scoring_scenario

    from niva.wosac.scoring import score_dataset

    scenes = [scoring_scenario("cv-000", seed=3, n_agents=3), scoring_scenario("cv-001", seed=4, n_agents=3)]
    shard = write_shard(tmp_path / "data" / "validation.tfrecord-00000-of-00001", scenes)
    run_rollouts("constant-velocity", str(shard), tmp_path / "out", num_rollouts=32, progress=False)
    def score():
        return score_dataset(tmp_path / "out" / "rollouts", str(shard), engine="fast", progress=False)
    first = score()
    store = Path(first.stores["fast"])
    raw = store.read_bytes()
    assert len(first.records) == 2 and not first.errors
    again = score()
    assert again.n_resumed == {"fast": 2} and store.read_bytes() == raw
    lines = raw.split(b"\n")
    store.write_bytes(lines[0] + b"\n" + lines[1][:40])
    with caplog.at_level(logging.WARNING):
        redone = score()
    assert redone.n_resumed == {"fast": 1}
    assert _warnings(caplog, "niva.wosac.scoring") == [f"{store} line 2 is damaged (not JSON): redoing scenario cv-001"]
    def timeless(recs):
        return json.dumps([{k: v for k, v in r.items() if k != "score_seconds"} for r in recs])
    assert timeless(redone.records) == timeless(first.records)  # NaN-safe: the same scores, field for field


# ----------------------------------------------------------------------------------------------------- cache
def test_cut_cache_shard_is_rebuilt_and_named(tmp_path, shards, caplog):
    from niva.data.cache import preprocess
    from niva.data.womd import expand_paths

    sources = expand_paths(shards)
    first = preprocess(sources, tmp_path / "c", progress=False)
    victim = tmp_path / "c" / first["shards"][0]["cache_file"]
    intact = victim.read_bytes()
    size = len(intact)
    os.truncate(victim, size - 10)
    with caplog.at_level(logging.WARNING):
        again = preprocess(sources, tmp_path / "c", progress=False)
    assert [e["cache_file"] for e in first["shards"][1:]] == again["reused"]
    warned = _warnings(caplog, "niva.data.cache_file")
    assert warned and set(warned) == {f"{victim} is damaged ({size - 10} bytes, no footer: cut short?): rebuilding it"}
    assert victim.read_bytes() == intact
    with open(victim, "ab") as f:  # bytes after the footer: the tail no longer matches the footer
        f.write(intact[-32:])
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        preprocess(sources, tmp_path / "c", progress=False)
    assert f"{victim} is damaged ({size + 32} bytes, expected {size}): rebuilding it" in _warnings(
        caplog, "niva.data.cache_file")
    assert victim.read_bytes() == intact
