"""Config loading, run reports, the leaderboard (published rows kept apart) and scenario plots - no TensorFlow."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from data_fixtures import write_shard
from scenario_builder import scoring_scenario
from scoring_fixtures import constant_velocity_rollouts

from niva.wosac.aggregate import METRIC_FIELDS
from niva.wosac.config import MetricsConfigError, load_metrics_config
from niva.wosac.scoring import ScoringResult, load_fast_engine, score_dataset

REPO = Path(__file__).resolve().parents[2]


def test_configs_load_from_any_working_directory(tmp_path):
    code = ("from niva.wosac.config import load_metrics_config as l; import sys; "
            "a, b = l('2024'), l('2025'); "
            "print(round(a.distance_to_road_edge.metametric_weight, 3), "
            "round(b.traffic_light_violation.metametric_weight, 3), 'tensorflow' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["0.1", "0.05", "False"]


def test_config_from_a_textproto_path_and_a_bad_name(tmp_path):
    base = load_metrics_config("2024")
    from niva.wosac.config import package_config_dir

    text = (package_config_dir() / "challenge_2024_config.textproto").read_text()
    custom = tmp_path / "light.textproto"
    custom.write_text(text.replace("metametric_weight: 0.25", "metametric_weight: 0.2", 1))
    cfg = load_metrics_config(custom)
    assert cfg.linear_speed.histogram.num_bins == base.linear_speed.histogram.num_bins
    assert cfg.collision_indication.metametric_weight != base.collision_indication.metametric_weight
    with pytest.raises(MetricsConfigError, match="2023"):
        load_metrics_config("2023")
    bad = tmp_path / "bad.textproto"
    bad.write_text("linear_speed: {{{")
    with pytest.raises(MetricsConfigError, match="bad.textproto"):
        load_metrics_config(bad)


def _result(n: int, seed: int, level: float) -> ScoringResult:
    rng = np.random.default_rng(seed)
    records = []
    for i in range(n):
        rec = {"scenario_id": f"r{seed}-{i}", "tl_guard_applied": i == 0, "score_seconds": 1.5, "engine": "official"}
        for f in METRIC_FIELDS:
            rec[f] = float(rng.uniform(1, 4) if "displacement" in f else np.clip(level + rng.normal(0, 0.05), 0, 1))
        records.append(rec)
    return ScoringResult(records=records, engine="official", by_engine={"official": records}, parity=None,
                         errors=[], missing_rollouts=[], unmatched_rollouts=[], n_resumed={"official": 0},
                         wall_seconds=1.0)


def test_leaderboard_lists_our_runs_first_and_published_rows_apart(tmp_path):
    from niva.wosac import published
    from niva.wosac.leaderboard import PUBLISHED_HEADING, write_leaderboard
    from niva.wosac.report import write_run_report

    runs = tmp_path / "runs"
    for name, level in (("weak-policy", 0.4), ("strong-policy", 0.8)):
        rdir = tmp_path / name / "rollouts"
        rdir.mkdir(parents=True)
        write_run_report(runs / name, _result(12, seed=len(name), level=level), config="2024", policy=name,
                         data="data/synth/validation/*", rollouts_dir=rdir, num_parameters=1_000_000, n_resamples=100)
    paths = write_leaderboard([runs], tmp_path / "leaderboard")
    md = paths["md"].read_text()
    ours, theirs = md.split(PUBLISHED_HEADING)
    assert ours.index("strong-policy") < ours.index("weak-policy")  # best realism first
    assert "1.0M" in ours and "[" in ours  # params and CIs shown for our rows
    for ref in published.TEST_LEADERBOARD:
        assert ref["model"] in theirs and f"| {ref['model']} |" not in ours
        assert f"{ref['realism_meta_metric']:.4f}" in theirs
    assert "-policy" not in theirs
    rows = list(csv.DictReader(paths["csv"].open()))
    sources = [r["source"] for r in rows]
    assert sources[:2] == ["ours", "ours"] and all(s.startswith("published") for s in sources[2:])
    assert len(rows) == 2 + len(published.TEST_LEADERBOARD)
    tex = paths["tex"].read_text()
    assert tex.index("strong-policy") < tex.index("Published WOMD test-split") < tex.index("KiGRAS")
    doc = json.loads((runs / "strong-policy" / "metrics.json").read_text())
    assert doc["tl_guard"]["n_scenarios"] == 1 and doc["n_scenarios"] == 12


def test_leaderboard_command_refuses_a_folder_without_runs(tmp_path):
    out = subprocess.run([sys.executable, "-m", "niva.cli", "leaderboard", "--runs", str(tmp_path / "nothing"),
                          "--out", str(tmp_path / "lb")], cwd=REPO, capture_output=True, text=True)
    assert out.returncode == 2 and "nothing" in out.stderr


def test_plot_writes_one_png_per_scenario(tmp_path):
    from niva.wosac.plot import plot_dataset

    scenarios = [scoring_scenario(f"plot-{k}", seed=k) for k in range(3)]
    shard = write_shard(tmp_path / "val.tfrecord-00000-of-00001", scenarios)
    rdir = tmp_path / "rollouts"
    rdir.mkdir()
    for s in scenarios[:2]:
        ro = constant_velocity_rollouts(s, speed_jitter=0.1)
        (rdir / f"{s.scenario_id}.binproto").write_bytes(ro.SerializeToString())
    paths = plot_dataset(str(shard), rdir, tmp_path / "plots", max_plots=5)
    assert [p.name for p in paths] == ["plot-0.png", "plot-1.png"]  # plot-2 has no rollouts
    for p in paths:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 20_000
    with pytest.raises(FileNotFoundError, match="plot-2"):
        plot_dataset(str(shard), rdir, tmp_path / "plots", scenario_ids=["plot-2"])


def test_fast_engine_without_its_entry_point_is_a_clear_error_before_any_work(tmp_path, monkeypatch):
    import types

    monkeypatch.setitem(sys.modules, "niva.wosac.fast", types.ModuleType("niva.wosac.fast"))
    with pytest.raises(RuntimeError, match="engine 'fast'"):
        load_fast_engine()
    shard = write_shard(tmp_path / "v.tfrecord-00000-of-00001", [scoring_scenario("f0")])
    (tmp_path / "rollouts").mkdir()
    with pytest.raises(RuntimeError, match="engine 'fast'"):
        score_dataset(tmp_path / "rollouts", str(shard), engine="both", progress=False)


def test_missing_and_unmatched_rollouts_are_reported_not_scored(tmp_path):
    shard = write_shard(tmp_path / "v.tfrecord-00000-of-00001", [scoring_scenario("m0"), scoring_scenario("m1")])
    rdir = tmp_path / "rollouts"
    rdir.mkdir()
    (rdir / "elsewhere.binproto").write_bytes(b"")
    result = score_dataset(rdir, str(shard), progress=False)  # nothing to score: no worker is started
    assert result.records == [] and result.missing_rollouts == ["m0", "m1"]
    assert result.unmatched_rollouts == ["elsewhere"]
