"""Compare two engines' per-scenario rows field by field (the evidence behind ``--engine both``)."""

from __future__ import annotations

# Tolerances the fast engine is held to (tests/wosac/test_fast_parity.py): meta-metric, likelihoods, minADE.
TOLERANCES: dict[str, float] = {"metametric": 1e-3, "min_average_displacement_error": 1e-4}
LIKELIHOOD_TOLERANCE = 2e-3
DEFAULT_TOLERANCE = 1e-3


def tolerance(field: str) -> float:
    if field in TOLERANCES:
        return TOLERANCES[field]
    return LIKELIHOOD_TOLERANCE if field.endswith("_likelihood") else DEFAULT_TOLERANCE


def compare(official_rows: list[dict], fast_rows: list[dict], key: str = "scenario_id") -> dict:
    """Largest absolute difference per metric field over the rows both engines scored (matched by ``key``,
    e.g. a (scenario, policy) label when one scenario carries several submissions).

    Returns ``{"n_scenarios", "fields": {field: {"max_abs_diff", "scenario_id", "official", "fast",
    "tolerance", "ok"}}, "ok", "missing_in_fast", "missing_in_official"}``. NaN on both sides counts as equal;
    NaN on one side is an infinite difference.
    """
    from niva.wosac.aggregate import max_field_differences  # the one per-field comparison

    off = {r[key]: r for r in official_rows}
    fast = {r[key]: r for r in fast_rows}
    common = [sid for sid in off if sid in fast]
    fields: dict[str, dict] = {}
    for name, worst in max_field_differences(official_rows, fast_rows, key=key).items():
        tol = tolerance(name)
        fields[name] = {"max_abs_diff": worst["max_abs_diff"], "scenario_id": worst["scenario_id"],
                        "official": worst["reference"], "fast": worst["other"], "tolerance": tol,
                        "ok": worst["max_abs_diff"] <= tol}
    return {
        "n_scenarios": len(common),
        "fields": fields,
        "ok": all(v["ok"] for v in fields.values()) and bool(common),
        "missing_in_fast": sorted(set(off) - set(fast)),
        "missing_in_official": sorted(set(fast) - set(off)),
    }


def format_report(report: dict) -> str:
    """A small fixed-width table, largest differences first."""
    lines = [f"fast vs official on {report['n_scenarios']} scenarios: {'OK' if report['ok'] else 'MISMATCH'}",
             f"{'field':42s} {'max|diff|':>10s} {'tol':>8s}  scenario"]
    for name, v in sorted(report["fields"].items(), key=lambda kv: -kv[1]["max_abs_diff"]):
        lines.append(f"{name:42s} {v['max_abs_diff']:10.2e} {v['tolerance']:8.0e}  {v['scenario_id']}"
                     + ("" if v["ok"] else "  <-- over tolerance"))
    return "\n".join(lines)
