"""``bench/levers.py``: variant parsing and the paired differences of ``--reference``, computed from the records
each variant's own evaluation returned (not from a store path the script guesses)."""

from __future__ import annotations

import pytest
from bench_fixtures import load_bench


def _levers():
    return load_bench("levers")


def _records(realism: list[float], ade: list[float]) -> list[dict]:
    return [{"scenario_id": f"s{i}", "metametric": r, "min_average_displacement_error": a}
            for i, (r, a) in enumerate(zip(realism, ade))]


def test_a_variant_names_a_checkpoint_and_typed_sampler_options():
    levers = _levers()
    name, kw = levers.parse_variant("gap0=models/x.pt:safety_gap=0,n_map=64,noise=fixed")
    assert name == "gap0"
    assert kw == {"checkpoint": "models/x.pt", "safety_gap": 0.0, "n_map": 64, "noise": "fixed"}
    with pytest.raises(SystemExit, match="expected NAME=CHECKPOINT"):
        levers.parse_variant("=models/x.pt")


def test_paired_differences_find_a_known_effect_and_a_known_null():
    levers = _levers()
    base = [0.70 + 0.01 * (i % 7) for i in range(40)]
    ade = [2.0 + 0.1 * (i % 5) for i in range(40)]
    records = {"ref": _records(base, ade),
               "better": _records([r + 0.02 for r in base], [a - 0.3 for a in ade]),
               # a null: +-0.01 alternating over the scenarios, mean 0
               "same": _records([r + (0.01 if i % 2 else -0.01) for i, r in enumerate(base)], ade)}
    rows = [{"variant": n} for n in records]
    levers.add_paired(rows, records, "ref")
    assert "paired_vs_reference" not in rows[0]
    better = rows[1]["paired_vs_reference"]
    assert better["realism_meta_metric"]["value"] == pytest.approx(0.02)
    assert better["realism_meta_metric"]["ci95"][0] > 0 and better["min_ade"]["ci95"][1] < 0
    assert better["realism_better_share"] == 1.0
    same = rows[2]["paired_vs_reference"]
    lo, hi = same["realism_meta_metric"]["ci95"]
    assert lo < 0 < hi and same["realism_better_share"] == 0.5
    with pytest.raises(SystemExit, match="no such variant"):
        levers.add_paired(rows, records, "missing")


def test_a_second_invocation_keeps_the_earlier_rows_of_variants_it_did_not_run(tmp_path):
    levers = _levers()
    earlier = [{"variant": "shipped", "realism_meta_metric": 0.80}, {"variant": "lever", "realism_meta_metric": 0.79}]
    now = [{"variant": "lever", "realism_meta_metric": 0.81}, {"variant": "new", "realism_meta_metric": 0.78}]
    merged = levers.merge_rows(now, earlier)
    assert [r["variant"] for r in merged] == ["lever", "new", "shipped"]
    assert merged[0]["realism_meta_metric"] == 0.81 and "earlier_run" not in merged[0]  # re-run: this run's row
    assert merged[2]["earlier_run"] and merged[2]["realism_meta_metric"] == 0.80
    assert levers._read_rows(tmp_path / "levers.json") == []
    (tmp_path / "levers.json").write_text("not json")
    with pytest.raises(SystemExit, match="levers.json"):
        levers._read_rows(tmp_path / "levers.json")
