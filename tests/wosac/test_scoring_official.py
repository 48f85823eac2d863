"""Official scoring end to end: constant-velocity rollouts from the runner, a killed scoring run that resumes,
the traffic-light guard, and the report files - all on two tiny scenarios (the official metric costs ~5 s each).

One module-scoped run is shared by the tests: ``niva evaluate`` is started in a subprocess, its (only) worker is
killed with SIGKILL as soon as the first scenario is saved, and the same command is run again to completion.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from data_fixtures import write_shard
from scenario_builder import scoring_scenario

REPO = Path(__file__).resolve().parents[2]
SCENARIO_IDS = ("cv-000", "cv-001-short-signals")


def _evaluate_cmd(rollouts: Path, shard: Path, out: Path) -> list[str]:
    return [sys.executable, "-m", "niva.cli", "evaluate", "--rollouts", str(rollouts), "--data", str(shard),
            "--out", str(out), "--workers", "1", "--no-progress", "--bootstrap", "200"]


def _read_jsonl(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


@pytest.fixture(scope="module")
def scored(tmp_path_factory):
    from niva.jobs.rollout_writer import run_rollouts
    from niva.wosac.rollout_folder import rollouts_dir

    root = tmp_path_factory.mktemp("official")
    scenarios = [scoring_scenario(SCENARIO_IDS[0], seed=3, n_agents=3),
                 scoring_scenario(SCENARIO_IDS[1], seed=4, n_agents=3, signal_steps=11)]
    shard = write_shard(root / "data" / "validation.tfrecord-00000-of-00001", scenarios)
    out = root / "constant-velocity"
    summary = run_rollouts("constant-velocity", str(shard), out, num_rollouts=32, progress=False)
    assert summary.simulated == 2 and not summary.failed
    store = out / "scoring" / "official-2024.jsonl"
    env = {**os.environ, "TF_CPP_MIN_LOG_LEVEL": "3"}

    proc = subprocess.Popen(_evaluate_cmd(rollouts_dir(out), shard, out), cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while time.time() < deadline and not (store.exists() and _read_jsonl(store)):
        if proc.poll() is not None:
            break
        time.sleep(0.1)
    first = _read_jsonl(store)
    assert len(first) == 1, "the first scenario should be saved before the second finishes"
    os.kill(first[0]["worker_pid"], signal.SIGKILL)
    stdout1, stderr1 = proc.communicate(timeout=60)
    after_kill = _read_jsonl(store)

    rerun = subprocess.run(_evaluate_cmd(rollouts_dir(out), shard, out), cwd=REPO, env=env,
                           capture_output=True, text=True, timeout=180)
    return {
        "root": root, "out": out, "shard": shard, "scenarios": scenarios, "store": store,
        "killed_rc": proc.returncode, "killed_stderr": stderr1, "after_kill": after_kill,
        "rerun": rerun, "final": _read_jsonl(store),
    }


def test_killed_scoring_run_resumes_without_recomputing(scored):
    assert scored["killed_rc"] == 3, scored["killed_stderr"]
    assert "rerun" in scored["killed_stderr"] and "scoring worker died" in scored["killed_stderr"]
    assert [r["scenario_id"] for r in scored["after_kill"]] == [SCENARIO_IDS[0]]
    assert scored["rerun"].returncode == 0, scored["rerun"].stderr
    final = scored["final"]
    # Exactly one line per scenario: the saved scenario was not scored again (same line, same worker pid).
    assert [r["scenario_id"] for r in final] == list(SCENARIO_IDS)
    assert final[0] == scored["after_kill"][0]
    assert final[1]["worker_pid"] != final[0]["worker_pid"]


def test_constant_velocity_scores_are_the_official_packages(scored):
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
    from waymo_open_dataset.wdl_limited.sim_agents_metrics import metrics

    from niva.wosac.aggregate import METRIC_FIELDS
    from niva.wosac.config import load_metrics_config
    from niva.wosac.submission import read_scenario_rollouts

    scenario = scored["scenarios"][0]
    rollouts = read_scenario_rollouts(scored["out"] / "rollouts" / f"{scenario.scenario_id}.binproto")
    reference = metrics.compute_scenario_metrics_for_bundle(load_metrics_config("2024"), scenario, rollouts)
    rec = scored["final"][0]
    for field in METRIC_FIELDS:
        assert rec[field] == pytest.approx(float(getattr(reference, field)), abs=1e-6), field
    # Constant velocity on a straight road: no collisions or offroad, a non-zero minADE, likelihoods in (0, 1].
    assert rec["simulated_collision_rate"] == 0.0 and rec["simulated_offroad_rate"] == 0.0
    assert rec["min_average_displacement_error"] > 0.1
    assert all(0.0 < rec[f] <= 1.0 for f in METRIC_FIELDS if f.endswith("_likelihood") or f == "metametric")


def test_traffic_light_guard_is_flagged_per_scenario(scored):
    from niva.wosac.official import TL_GUARD_NO_LANES, tl_guard_reason_from_map

    ok, guarded = scored["final"]
    assert ok["tl_guard_applied"] is False and ok["tl_guard_reason"] is None
    # 11 signal states for 91 steps: the official red-light feature raises; scored as "no violation", flagged.
    assert guarded["tl_guard_applied"] is True and "raised" in guarded["tl_guard_reason"]
    assert guarded["simulated_traffic_light_violation_rate"] == 0.0
    assert tl_guard_reason_from_map(scoring_scenario("x", surface_street_lanes=False)) == TL_GUARD_NO_LANES


def test_evaluate_writes_the_report(scored):
    from niva.wosac.aggregate import BUCKET_NAMES, METRIC_FIELDS

    out = scored["out"]
    doc = json.loads((out / "metrics.json").read_text())
    for name in ("realism_meta_metric", "kinematic_metrics", "interactive_metrics", "map_based_metrics", "min_ade",
                 "simulated_collision_rate", "simulated_offroad_rate", "simulated_traffic_light_violation_rate"):
        lo, hi = doc[name]["ci95"]
        assert lo <= doc[name]["value"] <= hi, name
    assert set(BUCKET_NAMES) <= set(doc)
    assert doc["n_scenarios"] == 2 and doc["config"] == "2024" and doc["policy"] == "constant-velocity"
    assert doc["engine"] == "official" and doc["complete"] is True
    assert doc["tl_guard"]["n_scenarios"] == 1 and doc["tl_guard"]["scenario_ids"] == [SCENARIO_IDS[1]]
    assert doc["ms_per_scenario"]["scoring"] > 0 and doc["ms_per_scenario"]["rollout"] > 0
    assert doc["num_parameters"] == 0
    table = pd.read_parquet(out / "scenario_metrics.parquet")
    assert list(table["scenario_id"]) == list(SCENARIO_IDS)
    means = np.array([doc["fields"][f]["value"] for f in METRIC_FIELDS])
    assert np.allclose(table[list(METRIC_FIELDS)].mean().to_numpy(), means)
    assert pd.read_csv(out / "scenario_metrics.csv").shape == table.shape
    summary = (out / "summary.md").read_text()
    assert "realism_meta_metric" in summary and "traffic-light guard" in summary
    assert "realism_meta_metric" in scored["rerun"].stdout


def test_engine_both_reuses_the_official_scores_and_reports_parity(scored):
    from niva.wosac.scoring import score_dataset

    result = score_dataset(scored["out"] / "rollouts", str(scored["shard"]), engine="both",
                           store_dir=scored["out"] / "scoring", progress=False)
    assert result.n_resumed["official"] == 2  # nothing re-scored by the official engine
    assert result.engine == "official" and [r["scenario_id"] for r in result.records] == list(SCENARIO_IDS)
    fast_ids = [r["scenario_id"] for r in result.by_engine["fast"]]
    assert fast_ids + [e["scenario_id"] for e in result.errors] == list(SCENARIO_IDS)
    parity = result.parity
    assert parity["reference"] == "official" and parity["n_scenarios_compared"] == len(fast_ids) >= 1
    assert parity["max_abs_diff"]["metametric"]["max_abs_diff"] < 1e-3


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc to find the processes")
def test_killed_evaluate_leaves_no_scoring_worker_behind(scored, tmp_path):
    """``kill -9`` of ``niva evaluate --engine official``: its TensorFlow worker and the resource tracker go too
    (they used to stay alive under PID 1, idle, ~0.9 GB each, forever)."""
    from proc_fixtures import children, kill_and_check

    from niva.memory import status_bytes
    from niva.wosac.rollout_folder import rollouts_dir

    env = {**os.environ, "TF_CPP_MIN_LOG_LEVEL": "3"}
    proc = subprocess.Popen(_evaluate_cmd(rollouts_dir(scored["out"]), scored["shard"], tmp_path / "eval"), cwd=REPO,
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)

    def worker_loaded() -> set[int]:  # the spawned scorer, once TensorFlow is in (its initializer has run)
        out = set()
        for pid in children(proc.pid):
            try:
                cmd = Path(f"/proc/{pid}/cmdline").read_bytes()
            except OSError:
                continue
            rss = status_bytes("VmRSS", pid)
            if b"spawn_main" in cmd and rss is not None and rss > 300_000 * 1024:
                out.add(pid)
        return out

    try:
        deadline = time.time() + 120
        while not worker_loaded():
            assert proc.poll() is None and time.time() < deadline, "the scoring worker never loaded TensorFlow"
            time.sleep(0.1)
        kill_and_check(proc, worker_loaded())
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
