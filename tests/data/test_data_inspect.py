"""`niva inspect`: the human table and the JSON Lines output, corrupt and empty files."""

from __future__ import annotations

import json
import os

from data_fixtures import write_shard
from scenario_builder import full_scenario, history_only_scenario, minimal_scenario

from niva.cli import main


def test_json_lines(tmp_path, capsys):
    path = write_shard(tmp_path / "a.tfrecord", [full_scenario("s0"), history_only_scenario("s2")], compress=True)
    assert main(["inspect", "--json", str(path)]) == 0
    recs = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [r["scenario_id"] for r in recs] == ["s0", "s2"]
    first = recs[0]
    assert first == {
        "file": str(path), "record_index": 0, "scenario_id": "s0", "num_tracks": 5, "num_sim_agents": 3,
        "num_eval_agents": 3, "current_time_index": 10, "num_steps": 91,
        "map_features": {"unset": 1, "lane": 3, "road_line": 1, "road_edge": 1, "stop_sign": 1, "crosswalk": 1,
                         "speed_bump": 1, "driveway": 1},
        "num_map_points": 23, "num_dynamic_map_states": 91, "num_signal_lanes": 2,
        "map_bbox": [-5.0, -6.0, 25.0, 7.5],
    }
    assert recs[1]["num_steps"] == 11 and recs[1]["num_dynamic_map_states"] == 11


def test_human_table(tmp_path, capsys):
    write_shard(tmp_path / "a.tfrecord", [full_scenario("s0"), minimal_scenario("s1")])
    (tmp_path / "b.tfrecord").write_bytes(b"")
    assert main(["inspect", str(tmp_path / "*.tfrecord")]) == 0
    lines = capsys.readouterr().out.splitlines()
    header = lines[1].split()
    assert header[:14] == ["scenario_id", "tracks", "sim", "eval", "now", "steps", "lane", "line", "edge", "stop",
                           "xwalk", "bump", "drive", "dyn"]
    row = lines[2].split()
    assert row[:18] == ["s0", "5", "3", "3", "10", "91", "3", "1", "1", "1", "1", "1", "1", "91",
                        "-5.0", "-6.0", "25.0", "7.5"]
    assert lines[3].split()[:6] == ["s1", "2", "2", "1", "10", "91"]
    assert "-- 2 scenarios" in lines and "-- 0 scenarios (empty file)" in lines
    assert lines[-1] == "2 scenarios in 2 file(s)"


def test_corrupt_file_exit_status_and_skip(tmp_path, capsys):
    path = write_shard(tmp_path / "c.tfrecord", [minimal_scenario("a"), minimal_scenario("b")])
    os.truncate(path, os.path.getsize(path) - 3)
    assert main(["inspect", "--json", str(path)]) == 2  # the CLI's exit status for a known error
    captured = capsys.readouterr()
    assert [json.loads(x)["scenario_id"] for x in captured.out.splitlines()] == ["a"]
    assert f"{path}: record 1" in captured.err and "rerun with --skip-corrupt" in captured.err
    assert len(captured.err.splitlines()) == 1 and "Traceback" not in captured.err
    assert main(["inspect", "--skip-corrupt", str(path)]) == 0
    captured = capsys.readouterr()
    lost = os.path.getsize(path) - len(minimal_scenario("a").SerializeToString()) - 16  # all of record 1 left
    assert "-- 1 scenario" in captured.out
    assert f"niva inspect: lost {lost} bytes in 1 damaged region(s)" in captured.err


def test_missing_path(tmp_path, capsys):
    assert main(["inspect", str(tmp_path / "nope.tfrecord")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("niva inspect: error: no such file") and "--skip-corrupt" not in err
