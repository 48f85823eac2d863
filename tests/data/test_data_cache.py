"""niva preprocess + ScenarioCache: round trip, resume, atomicity, version checks, corrupt input."""

from __future__ import annotations

import json
import os
import pickle

import numpy as np
import pytest
import torch
from data_fixtures import write_shard
from scenario_builder import full_scenario, history_only_scenario, minimal_scenario

from niva.atomic import temp_path
from niva.cli import main
from niva.data.cache import (
    CACHE_VERSION,
    MANIFEST,
    CacheError,
    CacheVersionError,
    ScenarioCache,
    flatten,
    preprocess,
)
from niva.data.scenario import resample_polylines, scenario_from_proto
from niva.data.tfrecord import CorruptRecordError
from niva.data.womd import expand_paths


def _protos():
    return [[full_scenario("s0"), minimal_scenario("s1", num_tracks=3)], [history_only_scenario("s2")]]


@pytest.fixture()
def src(tmp_path):
    groups = _protos()
    write_shard(tmp_path / "src" / "training.tfrecord-00000-of-00002", groups[0])
    write_shard(tmp_path / "src" / "training.tfrecord-00001-of-00002", groups[1], compress=True)
    return tmp_path / "src"


def _assert_same(a, b):
    fa, fb = flatten(a), flatten(b)
    assert fa.keys() == fb.keys()
    for key in fa:
        assert fa[key].dtype == fb[key].dtype and fa[key].shape == fb[key].shape, key
        np.testing.assert_array_equal(fa[key], fb[key], err_msg=key)


def test_round_trip_every_field(src, tmp_path):
    manifest = preprocess(expand_paths(src), tmp_path / "c", workers=1, map_spacing=0.5, progress=False)
    assert manifest["num_scenarios"] == 3 and manifest["num_shards"] == 2 and manifest["version"] == CACHE_VERSION
    cache = ScenarioCache(tmp_path / "c")
    assert isinstance(cache, torch.utils.data.Dataset) and len(cache) == 3 and cache.map_spacing == 0.5
    expected = [scenario_from_proto(p) for g in _protos() for p in g]
    for i, exp in enumerate(expected):
        _assert_same(cache[i], exp.replace(map=resample_polylines(exp.map, 0.5)))
    assert cache.scenario_ids() == ["s0", "s1", "s2"] and cache[-1].scenario_id == "s2"
    with pytest.raises(IndexError):
        cache[3]
    on_disk = json.loads((tmp_path / "c" / MANIFEST).read_text())
    first = on_disk["shards"][0]
    assert first["num_scenarios"] == 2
    assert first["source"]["size"] == os.path.getsize(src / "training.tfrecord-00000-of-00002")
    assert on_disk["map_spacing"] == 0.5


def test_original_points_with_spacing_zero(src, tmp_path):
    preprocess(expand_paths(src), tmp_path / "c", map_spacing=0, progress=False)
    _assert_same(ScenarioCache(tmp_path / "c")[0], scenario_from_proto(full_scenario("s0")))


def test_resume_skips_completed_shards(src, tmp_path):
    out = tmp_path / "c"
    sources = expand_paths(src)
    preprocess(sources, out, progress=False)
    files = sorted(out.glob("*.nsc"))
    stamps = [f.stat().st_mtime_ns for f in files]
    temp_path(out / "training.tfrecord-00000-of-00002.nsc").write_bytes(b"partial")  # as left by a killed run
    again = preprocess(sources, out, progress=False)
    assert again["num_reused_shards"] == 2 and [f.stat().st_mtime_ns for f in files] == stamps
    assert not list(out.glob(".*tmp*"))
    # a changed source is rebuilt, the other shard is kept
    write_shard(src / "training.tfrecord-00001-of-00002", [history_only_scenario("s2"), minimal_scenario("s3")])
    third = preprocess(sources, out, progress=False)
    assert third["num_reused_shards"] == 1 and third["num_scenarios"] == 4
    assert files[0].stat().st_mtime_ns == stamps[0]
    assert ScenarioCache(out)[3].scenario_id == "s3"
    # another map spacing rebuilds everything
    assert preprocess(sources, out, map_spacing=2.0, progress=False)["num_reused_shards"] == 0


def test_clear_errors_for_missing_or_foreign_cache(src, tmp_path):
    with pytest.raises(CacheError, match="niva preprocess"):
        ScenarioCache(tmp_path / "nowhere")
    out = tmp_path / "c"
    preprocess(expand_paths(src), out, progress=False)
    manifest = json.loads((out / MANIFEST).read_text())
    manifest["version"] = CACHE_VERSION + 1
    (out / MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(CacheVersionError, match=f"version {CACHE_VERSION + 1}.*rebuild"):
        ScenarioCache(out)
    manifest["version"] = CACHE_VERSION
    (out / MANIFEST).write_text(json.dumps(manifest))
    (out / "training.tfrecord-00001-of-00002.nsc").write_bytes(b"not a cache file at all, just bytes")
    cache = ScenarioCache(out)
    assert cache[0].scenario_id == "s0"
    with pytest.raises(CacheError, match="training.tfrecord-00001-of-00002.nsc"):
        cache[2]


def test_corrupt_source_stops_or_is_skipped(src, tmp_path):
    bad = src / "training.tfrecord-00000-of-00002"
    os.truncate(bad, os.path.getsize(bad) - 7)
    with pytest.raises(CorruptRecordError, match="record 1"):
        preprocess(expand_paths(src), tmp_path / "c", progress=False)
    assert not (tmp_path / "c" / "training.tfrecord-00000-of-00002.nsc").exists()  # atomic: nothing half-written
    manifest = preprocess(expand_paths(src), tmp_path / "c", skip_corrupt=True, progress=False)
    assert manifest["num_scenarios"] == 2 and manifest["num_skipped_records"] == 0  # a truncated tail: no record
    assert manifest["num_damaged_regions"] == 1 and manifest["num_bytes_lost"] == 12 + 4 + len(
        minimal_scenario("s1", num_tracks=3).SerializeToString()) - 7  # all that is left of record 1
    assert "record 1" in manifest["shards"][0]["skipped"][0]


def test_empty_shard(tmp_path):
    (tmp_path / "src").mkdir()
    (tmp_path / "src" / "a.tfrecord").write_bytes(b"")
    assert preprocess(expand_paths(tmp_path / "src"), tmp_path / "c", progress=False)["num_scenarios"] == 0
    assert len(ScenarioCache(tmp_path / "c")) == 0


def test_dataloader_and_pickling(src, tmp_path):
    preprocess(expand_paths(src), tmp_path / "c", progress=False)
    cache = ScenarioCache(tmp_path / "c", max_open_shards=1)
    ids = [cache[i].scenario_id for i in (2, 0, 2, 1)]  # evicts and reopens shards
    assert ids == ["s2", "s0", "s2", "s1"] and len(cache._open) == 1
    clone = pickle.loads(pickle.dumps(cache))
    assert clone[1].scenario_id == "s1"
    loader = torch.utils.data.DataLoader(cache, batch_size=None, shuffle=False)
    assert [a.scenario_id for a in loader] == ["s0", "s1", "s2"]


def test_cli_with_workers_and_resume(src, tmp_path, capsys):
    out = tmp_path / "c"
    args = ["preprocess", "--data", str(src / "*.tfrecord-*"), "--out", str(out), "--workers", "2", "--no-progress"]
    assert main(args) == 0
    assert "3 scenarios in 2 shards (0 already complete" in capsys.readouterr().out
    assert main(args) == 0
    assert "(2 already complete" in capsys.readouterr().out
    assert main(["preprocess", "--data", str(tmp_path / "none*"), "--out", str(out)]) == 2
    assert "no files match" in capsys.readouterr().err
    bad = src / "training.tfrecord-00000-of-00002"
    os.truncate(bad, os.path.getsize(bad) - 7)  # the error crosses back from the worker process intact
    assert main(args[:4] + [str(tmp_path / "fresh")] + args[5:]) == 2  # fresh --out: both shards go to workers
    err = capsys.readouterr().err
    assert f"{bad}: record 1: truncated" in err and "--skip-corrupt" in err
