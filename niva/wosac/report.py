"""The report of one scoring run: ``scenario_metrics.parquet`` (+ csv), ``metrics.json`` and ``summary.md``.

``metrics.json`` carries the leaderboard buckets under the official ``SimAgentsBucketedMetrics`` names, each as
``{"value": v, "ci95": [lo, hi]}``, every per-scenario field's dataset mean likewise, and the provenance a reader
needs to trust or reproduce the number: config, policy, data, engine, git commit, scenario counts, timings, the
traffic-light guard count, failures, and (engine both) the parity evidence. All files are written atomically.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from niva.atomic import atomic_write_text, atomic_write_with
from niva.git_state import git_state
from niva.wosac.aggregate import BUCKET_NAMES, METRIC_FIELDS, summarize
from niva.wosac.config import config_label, load_metrics_config, resolve_config_path

_LIST_LIMIT = 50  # scenario ids listed per category in metrics.json (the counts are always complete)


def read_rollout_timing(rollouts_dir: str | os.PathLike, scenario_ids: Sequence[str] | None = None) -> float | None:
    """Mean policy milliseconds per scenario over ``scenario_ids``, from the runner's ``_timing.jsonl``."""
    from niva.wosac.rollout_folder import read_timing

    timing = read_timing(rollouts_dir)
    ids = scenario_ids if scenario_ids is not None else list(timing)
    ms = [float(timing[s]["ms"]) for s in ids if s in timing and isinstance(timing[s].get("ms"), (int, float))]
    return sum(ms) / len(ms) if ms else None


def read_run_manifest(rollouts_dir: str | os.PathLike) -> dict[str, Any]:
    """The runner's ``_run.json`` (policy, its settings, seed, rollouts), or {} for rollouts made elsewhere."""
    from niva.wosac.rollout_folder import RUN_FILE

    path = Path(rollouts_dir) / RUN_FILE
    try:
        return json.loads(path.read_text()) if path.is_file() else {}
    except (OSError, json.JSONDecodeError):
        return {}


def _ids(records: Sequence[Mapping[str, Any]], key: str) -> list[str]:
    return [r["scenario_id"] for r in records if r.get(key)]


def build_metrics(
    result, config: str | os.PathLike, policy: str, data: Any, rollouts_dir: str | os.PathLike,
    num_parameters: int | None = None, n_resamples: int = 1000, seed: int = 0,
) -> dict[str, Any]:
    """The ``metrics.json`` document of a :class:`niva.wosac.scoring.ScoringResult`."""
    records = result.records
    cfg = load_metrics_config(config)
    manifest = read_run_manifest(rollouts_dir)
    settings = manifest.get("policy_settings") or {}
    if num_parameters is None and isinstance(settings.get("num_parameters"), int):
        num_parameters = settings["num_parameters"]
    summary = summarize(records, cfg, n_resamples=n_resamples, seed=seed)
    scored_ids = [r["scenario_id"] for r in records]
    score_s = [float(r["score_seconds"]) for r in records if isinstance(r.get("score_seconds"), (int, float))]
    cpu_s = [float(r["score_cpu_seconds"]) for r in records if isinstance(r.get("score_cpu_seconds"), (int, float))]
    tl_ids = _ids(records, "tl_guard_applied")
    doc: dict[str, Any] = {name: summary["buckets"][name] for name in BUCKET_NAMES}
    doc.update({
        "fields": summary["fields"],
        "n_scenarios": len(records),
        "complete": not result.errors,
        "config": config_label(config),
        "config_path": str(resolve_config_path(config)),
        "policy": policy,
        "policy_settings": settings,
        "closed_loop_compliant": settings.get("closed_loop_compliant"),  # False: an oracle reading the log
        "num_parameters": num_parameters,
        "data": [str(d) for d in data] if isinstance(data, (list, tuple)) else str(data),
        "rollouts": str(rollouts_dir),
        "engine": result.engine,
        "git_commit": git_state().label,
        "ms_per_scenario": {
            "rollout": read_rollout_timing(rollouts_dir, scored_ids),
            "scoring": 1000.0 * sum(score_s) / len(score_s) if score_s else None,
            "scoring_cpu": 1000.0 * sum(cpu_s) / len(cpu_s) if cpu_s else None,
        },
        "scoring_wall_seconds_this_run": result.wall_seconds,
        "n_resumed": result.n_resumed,
        "tl_guard": {
            "n_scenarios": len(tl_ids),
            "scenario_ids": tl_ids[:_LIST_LIMIT],
            "note": "red-light feature scored as 'no violation' (no surface-street lanes or signal states, "
                    "or the official red-light computation raised)",
        },
        "errors": {"n": len(result.errors), "items": result.errors[:_LIST_LIMIT]},
        "missing_rollouts": {"n": len(result.missing_rollouts), "scenario_ids": result.missing_rollouts[:_LIST_LIMIT]},
        "unmatched_rollouts": {"n": len(result.unmatched_rollouts),
                               "scenario_ids": result.unmatched_rollouts[:_LIST_LIMIT]},
        "parity": result.parity,
        "bootstrap": summary["bootstrap"],
        "scoring_stores": result.stores,
        "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
    })
    return doc


def _fmt(v: Any, digits: int = 4) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return f"{v:.{digits}f}" if isinstance(v, float) else str(v)


def summary_markdown(doc: Mapping[str, Any]) -> str:
    lines = [
        f"# WOSAC scores: {doc['policy']}",
        "",
        f"- data: `{doc['data']}`; rollouts: `{doc['rollouts']}`",
        f"- config: {doc['config']}; engine: {doc['engine']}; scenarios: {doc['n_scenarios']}; "
        f"git: {doc['git_commit'] or 'unknown'}",
        f"- ms/scenario: rollout {_fmt(doc['ms_per_scenario']['rollout'], 1)}, "
        f"scoring {_fmt(doc['ms_per_scenario']['scoring'], 1)} wall / "
        f"{_fmt(doc['ms_per_scenario'].get('scoring_cpu'), 1)} CPU (per scenario in one worker)",
        "",
        f"| metric | value | 95 % CI (bootstrap over {doc['n_scenarios']} scenarios) |",
        "|---|---|---|",
    ]
    for name in BUCKET_NAMES:
        e = doc[name]
        lines.append(f"| {name} | {_fmt(e['value'])} | [{_fmt(e['ci95'][0])}, {_fmt(e['ci95'][1])}] |")
    lines.append("")
    notes = []
    if doc["n_scenarios"] < 10:
        notes.append(f"Only {doc['n_scenarios']} scenario(s): a bootstrap over so few scenarios understates the "
                     "uncertainty; treat the intervals as indicative only.")
    if doc["tl_guard"]["n_scenarios"]:
        notes.append(f"{doc['tl_guard']['n_scenarios']} scenario(s) had the red-light feature scored as "
                     "'no violation' (traffic-light guard; see metrics.json `tl_guard`).")
    if doc["errors"]["n"]:
        notes.append(f"**{doc['errors']['n']} scenario(s) failed to score and are NOT in these numbers** "
                     "(see metrics.json `errors`; fix and rerun: finished scenarios are kept).")
    if doc["missing_rollouts"]["n"]:
        notes.append(f"{doc['missing_rollouts']['n']} scenario(s) of the data have no rollout file (not scored).")
    if doc["unmatched_rollouts"]["n"]:
        notes.append(f"{doc['unmatched_rollouts']['n']} rollout file(s) match no scenario of the data (ignored).")
    parity = doc.get("parity")
    if parity:
        worst = max(parity["max_abs_diff"].items(), key=lambda kv: kv[1]["max_abs_diff"])
        meta = parity["max_abs_diff"]["metametric"]["max_abs_diff"]
        notes.append(f"Parity fast vs official on {parity['n_scenarios_compared']} scenario(s): "
                     f"max |diff| metametric {meta:.2e}; largest field {worst[0]} {worst[1]['max_abs_diff']:.2e}.")
    if notes:
        lines += ["## Notes", ""] + [f"- {n}" for n in notes] + [""]
    return "\n".join(lines)


def scenario_table(records: Sequence[Mapping[str, Any]]):
    import pandas as pd

    extra = ("tl_guard_applied", "tl_guard_reason", "score_seconds", "score_cpu_seconds", "engine")
    cols = ["scenario_id", *METRIC_FIELDS, *extra]
    return pd.DataFrame([{c: r.get(c) for c in cols} for r in records], columns=cols)


def json_safe(value: Any) -> Any:
    """NaN/inf -> None, recursively (strict JSON for every reader; a NaN mean stays visible as null)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Mapping):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    return value


def write_run_report(out_dir: str | os.PathLike, result, **kwargs: Any) -> dict[str, Any]:
    """Write the three report files into ``out_dir`` (atomically) and return the metrics document."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    doc = build_metrics(result, **kwargs)
    table = scenario_table(result.records)
    atomic_write_with(out / "scenario_metrics.parquet", lambda p: table.to_parquet(p, index=False))
    atomic_write_with(out / "scenario_metrics.csv", lambda p: table.to_csv(p, index=False))
    atomic_write_text(out / "metrics.json", json.dumps(json_safe(doc), indent=2, allow_nan=False) + "\n")
    atomic_write_text(out / "summary.md", summary_markdown(doc))
    return doc
