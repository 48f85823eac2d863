"""Tables and plots render from the job's CSV files alone, like the paper's, with the published figures kept apart
and every cell a 95 % interval (here from results.csv only: t-intervals over the fixtures' seeds)."""

from __future__ import annotations

from pathlib import Path

import pytest

from niva.jobs.ablation_plot import render_plot
from niva.jobs.ablation_report import read_results_csv, render_latex, render_markdown, table_model, table_points
from niva.jobs.ablation_spec import load_spec
from niva.wosac import published

ROOT = Path(__file__).resolve().parents[2]
FIXTURES = ROOT / "tests" / "fixtures" / "ablations"
SPECS = ROOT / "bench" / "ablations"


@pytest.fixture
def neighbors():
    return load_spec(SPECS / "neighbors.yaml", seeds=[0, 1]), read_results_csv(FIXTURES / "neighbors_results.csv")


@pytest.fixture
def blocks():
    return load_spec(SPECS / "blocks.yaml"), read_results_csv(FIXTURES / "blocks_results.csv")


def test_rows_follow_the_paper_layout_with_intervals_over_seeds(neighbors):
    spec, rows = neighbors
    model = table_model(spec, rows)
    # the paper's order: N_agent outer, N_map inner
    assert [r["axes"] for r in model["body"]] == [["64", "2"], ["128", "2"], ["256", "2"], ["64", "5"],
                                                  ["128", "5"], ["256", "5"]]
    first = model["body"][0]
    # fixture seeds 0/1 of (64, 2): realism 0.50/0.52, minADE 2.10/2.30, ms 10/12; without per-scenario values
    # the interval is mean ± t(0.975, 1) s / sqrt(2) = mean ± 12.706 * |a - b| / 2
    # the fixture has no CPU-time column: a metric without values prints "-"
    assert first["ours"] == ["0.5100 [0.3829, 0.6371]", "2.2000 [0.9294, 3.4706]", "11.0 [-1.7, 23.7]", "-"]


def test_every_row_but_the_reference_gets_a_paired_difference_and_verdict(neighbors):
    spec, rows = neighbors
    points = {p.key: p for p in table_points(spec, rows)}
    assert spec.report.reference == {"eval.n_map": 128, "eval.n_agent": 5}
    assert points[(128, 5)].is_reference and not points[(64, 2)].is_reference
    body = {tuple(r["axes"]): r for r in table_model(spec, rows)["body"]}
    assert body[("128", "5")]["compare"] == ["reference"] * 4
    # without per-scenario values the difference is paired on the seeds: (64, 2) - (128, 5) realism -0.06 / -0.08,
    # minADE +0.20 / +0.36 -> t-intervals that cover 0
    none = "no detectable difference at this budget"
    assert body[("64", "2")]["compare"] == ["-0.0700 [-0.1971, 0.0571]", none, "+0.2800 [-0.7365, 1.2965]", none]
    # (256, 5): realism +0.02 and minADE -0.10 on both seeds -> both "better" (higher realism, lower minADE)
    assert body[("256", "5")]["compare"] == ["+0.0200 [0.0200, 0.0200]", "better",
                                             "-0.1000 [-0.1000, -0.1000]", "better"]


def test_published_figures_sit_in_their_own_labelled_columns(neighbors):
    spec, rows = neighbors
    model = table_model(spec, rows)
    for row, pub in zip(model["body"], published.NEIGHBORS):  # same order as the paper's table
        assert row["axes"] == [str(pub["n_map"]), str(pub["n_agent"])]
        assert row["paper"] == [f"{pub['realism_meta_metric']:.4f}", f"{pub['min_ade']:.4f}",
                                f"{pub['ms_per_scenario']:.1f}"]
        assert not set(row["paper"]) & set(row["ours"])
    md = render_markdown(spec, rows)
    header = md.splitlines()[4]
    # ours: 4 metrics + (difference, verdict) for realism and minADE
    assert header.count(f"[{published.ABLATION_LABEL}]") == 3 and header.count("[ours]") == 8
    assert "Δ realism vs ref [ours]" in header and "minADE verdict [ours]" in header
    assert "not comparable with ours" in md and "95 % intervals" in md


def test_out_of_memory_cell_keeps_its_measured_memory(blocks):
    spec, rows = blocks
    body = table_model(spec, rows)["body"]
    assert body[2]["axes"] == ["3"]
    realism, min_ade, params, memory = body[2]["ours"]
    assert realism == min_ade == "out of memory"
    assert params == "400,000" and memory == "260.0 (out of memory)"
    assert body[2]["paper"] == ["out of GPU memory", "out of GPU memory"]
    assert body[0]["ours"] == ["0.5000", "2.0000", "200,000", "100.0"]  # one seed: no interval to show
    assert body[0]["compare"] == ["reference"] * 4
    assert body[1]["compare"] == ["+0.0200", "-", "-0.1000", "-"]  # one seed, no per-scenario values: no verdict
    assert body[2]["compare"] == ["out of memory", "-", "out of memory", "-"]


def test_latex_has_two_column_groups_and_escapes(neighbors):
    spec, rows = neighbors
    tex = render_latex(spec, rows)
    assert "\\multicolumn{8}{c}{ours}" in tex
    assert "\\multicolumn{3}{c}{paper (WOMD val, published)}" in tex
    assert "$\\Delta$ realism vs ref" in tex and "Δ" not in tex and "±" not in tex
    body = [line for line in tex.splitlines() if line.startswith("64 & 2 &")]
    assert body and body[0].count("&") == 12


def test_data_ratio_axis_prints_percent_and_matches_published():
    spec = load_spec(SPECS / "data_ratio.yaml")
    rows = [dict(job="data_ratio", profile="fixture", cell_key=f"data_ratio={r}__seed=0", seed=0, status="ok",
                 data_ratio=r, realism_meta_metric=0.4, min_ade=3.0) for r in (0.01, 0.1, 0.2, 1.0)]
    body = table_model(spec, rows)["body"]
    assert [b["axes"] for b in body] == [["1 %"], ["10 %"], ["20 %"], ["100 %"]]
    assert [b["paper"][0] for b in body] == ["0.6285", "0.7028", "0.7412", "0.7594"]


def test_plot_is_written(neighbors, blocks, tmp_path):
    for spec, rows in (neighbors, blocks):
        path = render_plot(spec, rows, table_points(spec, rows), tmp_path / f"{spec.name}.png")
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
