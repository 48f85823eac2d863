"""``niva control-study`` (``make control-study``): do NIVA's intention and style latents mean what they claim?

Measured against the synthetic world's ground truth (``DATA/latents/<split>.parquet``) on the validation split,
with everything the measures learn (the intention -> manoeuvre map, the style direction) fitted on the training
split only. Stages, each cached in ``OUT/cache/`` (atomic ``.npz`` files that record the settings they were made
with: a rerun skips a finished stage with the same settings and redoes one whose settings changed):

1. ``agents_train`` / ``agents_val``: ``q(z)``, ``q(b)`` of every studied agent (vehicles and cyclists valid at
   the current step with >= ``min_future_steps`` logged future steps) from its logged trajectory, its logged
   manoeuvre (lane graph), feasible manoeuvres, speeds, end point, truth (``niva.sim.control_study``).
2. fits (training only, cheap, not cached): k -> manoeuvre by majority, the style directions
   (``niva.sim.control_measures.fit_controls``).
3. ``forced_k<k>``: per learned intention, every validation agent for which k's manoeuvre is feasible has
   ``z = k`` (all at once, one run per k), ``--rollouts`` rollouts; their manoeuvres and the scenarios' WOSAC
   rows. ``unforced``: the same seeds unconditioned (the chance level and the collision / offroad reference).
4. ``sweep_<i>``: every agent replayed with its inferred factors, the studied agents' style along ``w`` set to
   ``s`` (common seeds); free-flow speed, headway.
5. ``realism_unconditioned`` / ``realism_inferred``: ``--realism-rollouts`` (32: WOSAC's count) rollouts of
   the unconditioned policy and of the latents of the log (``niva-oracle-latents``), fast-engine WOSAC rows.

Then ``OUT/control.json``, ``OUT/table.md`` and the figures (``niva.jobs.control_study_plot``; also
``niva plot --control --study OUT``).
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from niva.devices import resolve_device
from niva.errors import NivaError

DEFAULT_OUT = Path("reports/control")
DEFAULT_DATA = Path("data/synth")
CACHE = "cache"
# --quick: sizes for a smoke run (minutes on 2 cores); explicitly given options win.
QUICK = {"max_scenarios": 8, "train_scenarios": 48, "rollouts": 2, "realism_rollouts": 8, "bootstrap": 200}


class StudyError(ValueError, NivaError):
    """The study cannot run on the given data (no studied agents, no validation split, ...)."""


@dataclass(frozen=True)
class StudySettings:
    data: str = str(DEFAULT_DATA)
    checkpoint: str | None = None
    out: str = str(DEFAULT_OUT)
    max_scenarios: int | None = None  # validation scenarios (None: all)
    train_scenarios: int | None = 1000  # training scenarios for the fits (None: all; synthetic default: all 1000)
    rollouts: int = 4  # per forced intention / sweep value (and the unforced reference)
    realism_rollouts: int = 32
    styles: tuple[float, ...] = (-2.0, -1.0, 0.0, 1.0, 2.0)
    sweep_direction: str = "true_style"  # or "speed" (falls back to speed without ground truth)
    seed: int = 0
    bootstrap: int = 1000
    batch_size: int = 8
    min_future_steps: int = 40
    config: str = "2024"
    device: str = "cpu"
    examples: int = 3
    skip_corrupt: bool = False
    fresh: bool = False  # ignore the cache
    progress: bool = True
    stages: tuple[str, ...] = ("intention", "style", "forced", "sweep", "realism")


# ================================================================================================ cache


def model_fingerprint(model) -> str:
    h = hashlib.sha256()
    for name, t in sorted(model.state_dict().items()):
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def data_fingerprint(data: str | os.PathLike) -> str:
    """The synthetic manifest's content when present, else the names and sizes of the split files."""
    data = Path(data)
    man = data / "manifest.json"
    h = hashlib.sha256()
    if man.is_file():
        h.update(man.read_bytes())
    else:
        for p in sorted(data.glob("*/*.tfrecord*")):
            h.update(f"{p.relative_to(data)}:{p.stat().st_size}".encode())
    return h.hexdigest()[:16]


class StageCache:
    """``OUT/cache/<name>.npz`` files with a ``_key`` (the JSON of the settings that made them)."""

    def __init__(self, folder: Path, fresh: bool = False):
        self.folder = folder
        self.fresh = fresh

    def path(self, name: str) -> Path:
        return self.folder / f"{name}.npz"

    def get(self, name: str, key: dict) -> dict[str, np.ndarray] | None:
        p = self.path(name)
        if self.fresh or not p.is_file():
            return None
        try:
            with np.load(p, allow_pickle=False) as z:
                if str(z["_key"]) != json.dumps(key, sort_keys=True):
                    return None
                return {k: z[k] for k in z.files if k != "_key"}
        except (OSError, ValueError, KeyError):  # a damaged or foreign file: redo the stage
            return None

    def has(self, name: str, key: dict) -> bool:
        return self.get(name, key) is not None

    def put(self, name: str, key: dict, arrays: dict[str, Any]) -> dict[str, np.ndarray]:
        from niva.atomic import atomic_write_with

        out = {k: np.asarray(v) for k, v in arrays.items()}
        payload = {**out, "_key": np.asarray(json.dumps(key, sort_keys=True))}
        atomic_write_with(self.path(name), lambda tmp: np.savez(tmp, **payload))
        return out


def _records(x) -> list[dict]:
    return json.loads(str(x))


# ================================================================================================ data


def _split_files(data: str, split: str) -> list[str]:
    from niva.data.womd import expand_paths, split_glob

    try:
        files = [str(p) for p in expand_paths(split_glob(data, split))]
    except FileNotFoundError:
        files = []
    if not files:
        raise StudyError(f"{data}/{split} holds no *.tfrecord-* shards (generate the data with `make data`, or "
                         f"give --data DIR with training/ and validation/)")
    return files


def _iter_split(data: str, split: str, skip_corrupt: bool, with_protos: bool, limit: int | None):
    from niva.data.womd import iter_checked_scenarios

    n = 0
    for path in _split_files(data, split):
        for _, proto, arr in iter_checked_scenarios(path, skip_corrupt=skip_corrupt):
            if limit is not None and n >= limit:
                return
            if arr.num_steps <= arr.current_time_index + 1:
                continue  # no logged future (a test split)
            n += 1
            yield (proto, arr) if with_protos else arr


def _bar(total, desc, enabled):
    from niva.progress import progress_bar

    return progress_bar(total=total, desc=f"control-study: {desc}", unit="scenario", disable=not enabled, leave=False)


# ================================================================================================ the job


def _settings_for(settings: StudySettings, model, fp: str) -> dict:
    return {"model": fp, "data": data_fingerprint(settings.data), "seed": settings.seed, "agent_table": 2,
            "min_future_steps": settings.min_future_steps, "max_scenarios": settings.max_scenarios}


def run_study(settings: StudySettings, model=None) -> dict[str, Any]:
    """Run (or resume) the study; returns the ``control.json`` document. ``model``: a loaded NIVA (tests);
    default: ``settings.checkpoint`` or the default checkpoint (checked against the data, trained if missing)."""

    from niva.model.checkpoint import load_checkpoint
    from niva.sim.control_measures import (
        classifier_check,
        fit_controls,
        forced_items,
        forced_measures,
        intention_measures,
        style_measures,
        supervised_style_prediction,
        sweep_measures_summary,
    )
    from niva.sim.control_study import (
        AgentTable,
        ForcedIntentionPolicy,
        StyleSweepPolicy,
        classify_rollouts,
        collect_agents,
        load_truth,
        simulate,
        sweep_measures,
    )
    from niva.sim.niva_policy import NivaOracleLatentsPolicy, NivaPolicy
    from niva.wosac import control_metrics as cm

    t_start = time.perf_counter()
    out = Path(settings.out)
    cache = StageCache(out / CACHE, settings.fresh)
    checkpoint = settings.checkpoint
    if model is None:
        if checkpoint is None:
            from niva.jobs.prepare import ensure_default_checkpoint

            checkpoint = str(ensure_default_checkpoint(progress=settings.progress, data_dir=settings.data))
        model, _ = load_checkpoint(checkpoint, resolve_device(settings.device))
    model = model.eval()
    cfg = model.cfg
    K = cfg.num_intentions
    fp = model_fingerprint(model)
    base_key = _settings_for(settings, model, fp)
    latents = Path(settings.data) / "latents"
    timings: dict[str, float] = {}

    def policy_kwargs():
        return {"model": model, "checkpoint": checkpoint, "device": settings.device}

    # ---- 1. agents
    t0 = time.perf_counter()
    key = {**base_key, "stage": "agents_train", "train_scenarios": settings.train_scenarios, "max_scenarios": None}
    def agents(stage: str, key: dict, split: str, scenarios, total: int) -> AgentTable:
        """The stage's per-agent table (q(z), q(b), speeds, truth) from the cache, or computed and cached."""
        got = cache.get(stage, key)
        if got is None:
            bar = _bar(total, f"q(z), q(b) on {split}", settings.progress)
            table = collect_agents(model, scenarios, truth=load_truth(latents / f"{split}.parquet"),
                                   min_future_steps=settings.min_future_steps, batch_size=settings.batch_size,
                                   progress=bar)
            bar.close()
            got = cache.put(stage, key, table.to_arrays())
        return AgentTable.from_arrays(got)

    train_scenarios = _iter_split(settings.data, "training", settings.skip_corrupt, False, settings.train_scenarios)
    train = agents("agents_train", key, "training", train_scenarios, settings.train_scenarios)
    timings["agents_train"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    val_pairs = list(_iter_split(settings.data, "validation", settings.skip_corrupt, True, settings.max_scenarios))
    if not val_pairs:
        raise StudyError(f"{settings.data}/validation: no scenario with a logged future")
    protos = [p for p, _ in val_pairs]
    arrays = [a for _, a in val_pairs]
    key = {**base_key, "stage": "agents_val"}
    val = agents("agents_val", key, "validation", arrays, len(arrays))
    timings["agents_val"] = time.perf_counter() - t0
    if len(val) == 0:
        raise StudyError(f"{settings.data}/validation: no vehicle or cyclist with >= {settings.min_future_steps} "
                         "logged future steps (lower --min-future-steps?)")
    by_id = {a.scenario_id: i for i, a in enumerate(arrays)}
    rows_of: dict[str, list[int]] = {}
    for i, sid in enumerate(val.scenario_id):
        rows_of.setdefault(str(sid), []).append(i)

    # ---- 2. fits on training
    fit = fit_controls(train, K)
    direction_name = "direction_true_style" if settings.sweep_direction == "true_style" else "direction_speed"
    direction = fit.get(direction_name) or fit.get("direction_speed") or fit.get("direction_true_style")
    fit["sweep_direction"] = direction_name if fit.get(direction_name) else (
        "direction_speed" if fit.get("direction_speed") else "direction_true_style")
    mapping = fit["mapping"]
    n_boot, seed = settings.bootstrap, settings.seed

    doc: dict[str, Any] = {"settings": {**asdict(settings), "checkpoint": checkpoint, "model_fingerprint": fp,
                                        "num_intentions": K, "style_dim": cfg.style_dim},
                           "fit": fit, "n_validation_scenarios": len(arrays), "n_validation_agents": len(val),
                           "n_training_agents": len(train)}
    has_truth = bool((val.true_intention != "").any())

    # ---- intention and style recovery (no simulation)
    if "intention" in settings.stages and has_truth:
        im = intention_measures(val, K, n_boot, seed, labelled=cfg.intention_labels != "none")
        doc["intention_nmi"] = im["model"]
        if "labelled" in im:
            doc["intention_nmi_training_posterior"] = im["labelled"]
        doc["baseline_intention_nmi_kmeans"] = im["baseline"]
        doc["reference_intention_nmi_log_classifier"] = im["reference"]
        doc["intention_nmi"]["baseline"] = {k: im["baseline"][k] for k in ("value", "ci95", "n", "name")}
    if "style" in settings.stages and np.isfinite(val.true_style).any():
        sm = style_measures(val, fit, n_boot, seed, supervised_style_prediction(train, val, seed))
        primary = sm["direction_true_style"] or sm["direction_speed"]
        doc["style_spearman"] = {**primary, "direction": "direction_true_style" if sm["direction_true_style"]
                                 else "direction_speed"}
        doc["style_spearman_speed_direction"] = sm["direction_speed"]
        doc["baseline_style_spearman_mean_speed"] = sm["baseline"]
        doc["style_spearman"]["baseline"] = {k: sm["baseline"][k] for k in ("value", "ci95", "n", "name")}
        if sm["reference_supervised"] is not None:
            doc["reference_style_spearman_supervised"] = sm["reference_supervised"]
    if has_truth:
        doc["classifier_check"] = classifier_check(val)

    # ---- examples for the figures (chosen before the forced runs, which record their rollouts)
    items = forced_items(val, mapping)
    examples = _choose_examples(val, items, mapping, settings.examples)
    _save_examples(cache, base_key, arrays, by_id, val, examples)
    example_rows = {int(r): e for e, r in enumerate(examples)}

    # ---- 3. forced intentions (+ the unforced reference with the same seeds)
    unforced_labels = None
    unforced_rows: list[dict] = []
    forced: dict[int, dict] = {}
    forced_rows: dict[int, list[dict]] = {}
    if "forced" in settings.stages:
        t0 = time.perf_counter()
        key = {**base_key, "stage": "unforced", "rollouts": settings.rollouts, "config": settings.config}
        got = cache.get("unforced", key)
        if got is None:
            scen = [a for a in arrays if a.scenario_id in rows_of]
            bar = _bar(len(scen), f"unconditioned x {settings.rollouts}", settings.progress)
            ro = simulate(NivaPolicy(**policy_kwargs()), scen, settings.rollouts, settings.seed,
                          settings.batch_size, bar)
            bar.close()
            labels = np.full((len(val), settings.rollouts), "", dtype=object)
            ex = {}
            for a, r in zip(scen, ro):
                rows = rows_of[a.scenario_id]
                labels[rows] = classify_rollouts(a, r, val.track_index[rows])
                for row in rows:
                    if row in example_rows:
                        ex[f"example_{example_rows[row]}"] = _agent_xy(a, r, int(val.track_index[row]))
            rows_scored, _ = cm.score([protos[by_id[a.scenario_id]] for a in scen], ro, settings.config)
            got = cache.put("unforced", key, {"labels": labels.astype(str), "records": json.dumps(rows_scored), **ex})
        unforced_labels = got["labels"]
        unforced_rows = _records(got["records"])
        for k in range(K):
            rows = items[k]
            if len(rows) == 0:
                continue
            key = {**base_key, "stage": f"forced_{k}", "rollouts": settings.rollouts, "config": settings.config,
                   "mapping": mapping[k], "rows": len(rows)}
            got = cache.get(f"forced_k{k}", key)
            if got is None:
                assign = {(str(val.scenario_id[r]), int(val.track_index[r])): k for r in rows}
                scen_ids = sorted({str(val.scenario_id[r]) for r in rows}, key=lambda s: by_id[s])
                scen = [arrays[by_id[s]] for s in scen_ids]
                bar = _bar(len(scen), f"forced z={k} ({mapping[k]}) x {settings.rollouts}", settings.progress)
                ro = simulate(ForcedIntentionPolicy(assign, **policy_kwargs()), scen, settings.rollouts,
                              settings.seed, settings.batch_size, bar)
                bar.close()
                labels = np.full((len(val), settings.rollouts), "", dtype=object)
                ex = {}
                wanted = set(rows.tolist())
                for a, r in zip(scen, ro):
                    mine = [row for row in rows_of[a.scenario_id] if row in wanted]
                    labels[mine] = classify_rollouts(a, r, val.track_index[mine])
                    for row in mine:
                        if row in example_rows:
                            ex[f"example_{example_rows[row]}"] = _agent_xy(a, r, int(val.track_index[row]))
                rows_scored, _ = cm.score([protos[by_id[a.scenario_id]] for a in scen], ro, settings.config)
                got = cache.put(f"forced_k{k}", key, {"rows": rows, "labels": labels[rows].astype(str),
                                                      "records": json.dumps(rows_scored), **ex})
            forced[k] = {"rows": got["rows"], "labels": got["labels"]}
            forced_rows[k] = _records(got["records"])
        timings["forced"] = time.perf_counter() - t0
        fm = forced_measures(val, mapping, forced, unforced_labels, n_boot, seed)
        fm["mapping"] = mapping
        doc["forced_intention_success"] = fm
        doc["forced_intention_rates"] = _forced_rates(forced_rows, unforced_rows, n_boot, seed)

    # ---- 4. style sweep
    if "sweep" in settings.stages and direction is not None:
        t0 = time.perf_counter()
        scen = [a for a in arrays if a.scenario_id in rows_of]
        chosen = set(val.keys())
        free = np.full((len(val), len(settings.styles)), np.nan)
        head = free.copy()
        speed = free.copy()
        for i, s in enumerate(settings.styles):
            key = {**base_key, "stage": "sweep", "rollouts": settings.rollouts, "s": float(s),
                   "direction": [round(v, 8) for v in direction]}
            got = cache.get(f"sweep_{i}", key)
            if got is None:
                bar = _bar(len(scen), f"style s={s:+g} x {settings.rollouts}", settings.progress)
                ro = simulate(StyleSweepPolicy(chosen, direction, s, **policy_kwargs()), scen, settings.rollouts,
                              settings.seed, settings.batch_size, bar)
                bar.close()
                res = {k: np.full((len(val), settings.rollouts), np.nan)
                       for k in ("free_speed", "headway", "mean_speed")}
                for a, r in zip(scen, ro):
                    rows = rows_of[a.scenario_id]
                    m = sweep_measures(a, r, val.track_index[rows])
                    for k2 in res:
                        res[k2][rows] = m[k2]
                got = cache.put(f"sweep_{i}", key, res)
            with np.errstate(all="ignore"):
                free[:, i] = _nanmean_rows(got["free_speed"])
                head[:, i] = _nanmean_rows(got["headway"])
                speed[:, i] = _nanmean_rows(got["mean_speed"])
        timings["sweep"] = time.perf_counter() - t0
        doc["style_monotonic_fraction"] = sweep_measures_summary(val, settings.styles, free, head, speed, n_boot, seed)
        doc["style_monotonic_fraction"]["direction"] = fit["sweep_direction"]
        curves_key = {**base_key, "stage": "sweep_curves", "styles": list(settings.styles),
                      "rollouts": settings.rollouts, "direction": [round(v, 8) for v in direction]}
        if not cache.has("sweep_curves", curves_key):
            cache.put("sweep_curves", curves_key,
                      {"free_speed": free, "headway": head, "mean_speed": speed,
                       "styles": np.asarray(settings.styles, np.float64), "agent_type": val.agent_type,
                       "true_style": val.true_style})

    # ---- 5. cost of control: realism of unconditioned sampling vs the latents of the log
    if "realism" in settings.stages:
        t0 = time.perf_counter()
        recs = {}
        for name, cls in (("unconditioned", NivaPolicy), ("inferred", NivaOracleLatentsPolicy)):
            key = {**base_key, "stage": f"realism_{name}", "rollouts": settings.realism_rollouts,
                   "config": settings.config}
            got = cache.get(f"realism_{name}", key)
            if got is None:
                bar = _bar(len(arrays), f"realism, {name} x {settings.realism_rollouts}", settings.progress)
                ro = simulate(cls(**policy_kwargs()), arrays, settings.realism_rollouts, settings.seed,
                              settings.batch_size, bar)
                bar.close()
                rows_scored, errors = cm.score(protos, ro, settings.config)
                got = cache.put(f"realism_{name}", key, {"records": json.dumps(rows_scored),
                                                          "errors": json.dumps(errors)})
            recs[name] = _records(got["records"])
        timings["realism"] = time.perf_counter() - t0
        for name, label in (("unconditioned", "realism_unconditioned"), ("inferred", "realism_inferred_latents")):
            doc[label] = {**cm.mean_entry(recs[name], "metametric", n_boot, seed),
                          "rollouts": settings.realism_rollouts,
                          "min_ade": cm.mean_entry(recs[name], "min_average_displacement_error", n_boot, seed),
                          "collision_rate": cm.mean_entry(recs[name], "simulated_collision_rate", n_boot, seed),
                          "offroad_rate": cm.mean_entry(recs[name], "simulated_offroad_rate", n_boot, seed)}
        doc["realism_inferred_minus_unconditioned"] = cm.paired_difference(recs["inferred"], recs["unconditioned"],
                                                                           "metametric", n_boot, seed)
        doc["min_ade_inferred_minus_unconditioned"] = cm.paired_difference(
            recs["inferred"], recs["unconditioned"], "min_average_displacement_error", n_boot, seed)

    doc["targets"] = _targets(doc)
    timings["total"] = time.perf_counter() - t_start
    doc["seconds"] = {k: round(v, 1) for k, v in timings.items()}
    write_outputs(out, doc)
    return doc


def _purity(value: float | None) -> str:
    return "-" if value is None else format(value, ".2f")


def _nanmean_rows(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, np.float64)
    n = np.isfinite(x).sum(1)
    return np.where(n > 0, np.nansum(x, 1) / np.maximum(n, 1), np.nan)


def _agent_xy(arr, rollouts, track: int) -> np.ndarray:
    oid = int(arr.tracks.object_id[track])
    col = int(np.flatnonzero(rollouts.object_id == oid)[0])
    return rollouts.trajectory[:, col, :, :2].astype(np.float32)


def _choose_examples(val, items: dict[int, np.ndarray], mapping, count: int) -> list[int]:
    """Up to ``count`` validation rows (one per scenario, vehicles first) with the most distinct feasible mapped
    manoeuvres."""
    if count <= 0 or len(val) == 0:
        return []
    manoeuvres = np.zeros(len(val), np.int64)
    for m in {mm for mm in mapping if mm}:
        ks = [k for k, mm in enumerate(mapping) if mm == m]
        hit = np.zeros(len(val), bool)
        for k in ks:
            hit[items.get(k, np.zeros(0, np.int64))] = True
        manoeuvres += hit
    order = sorted(range(len(val)), key=lambda r: (-manoeuvres[r], val.agent_type[r] != 1, -val.speed_now[r], r))
    out, seen = [], set()
    for r in order:
        if val.scenario_id[r] in seen:
            continue
        out.append(int(r))
        seen.add(val.scenario_id[r])
        if len(out) >= count:
            break
    return out


def _save_examples(cache: StageCache, base_key: dict, arrays, by_id, val, examples: list[int]) -> None:
    """Map lanes / road edges, history and logged future of the example agents (what the figure draws)."""
    from niva.data.scenario import MapType

    key = {**base_key, "stage": "examples", "rows": [int(r) for r in examples]}
    if cache.has("examples", key):
        return
    data: dict[str, Any] = {"count": len(examples)}
    for e, row in enumerate(examples):
        arr = arrays[by_id[str(val.scenario_id[row])]]
        t = int(val.track_index[row])
        tr = arr.tracks
        m = arr.map
        lines, kinds = [], []
        for f in range(m.num_features):
            kind = int(m.feature_type[f])
            if kind in (MapType.LANE, MapType.ROAD_EDGE):
                lines.append(m.polyline(f)[:, :2].astype(np.float32))
                kinds.append(kind)
        offsets = np.concatenate([[0], np.cumsum([len(p) for p in lines])]).astype(np.int64)
        now = arr.current_time_index
        data[f"e{e}_scenario"] = str(arr.scenario_id)
        data[f"e{e}_object"] = int(tr.object_id[t])
        data[f"e{e}_row"] = int(row)
        data[f"e{e}_points"] = np.concatenate(lines) if lines else np.zeros((0, 2), np.float32)
        data[f"e{e}_offsets"] = offsets
        data[f"e{e}_kinds"] = np.asarray(kinds, np.int64)
        data[f"e{e}_history"] = np.stack([tr.x[t, :now + 1], tr.y[t, :now + 1]], -1)[tr.valid[t, :now + 1]]
        data[f"e{e}_future"] = np.stack([tr.x[t, now + 1:], tr.y[t, now + 1:]], -1)[tr.valid[t, now + 1:]]
        data[f"e{e}_true_intention"] = str(val.true_intention[row])
        sim = np.flatnonzero(arr.is_sim_agent)
        data[f"e{e}_others"] = np.stack([tr.x[sim, now], tr.y[sim, now]], -1)
    cache.put("examples", key, data)


def _mean_of(values: np.ndarray):
    return lambda idx: float(values[idx].mean()) if len(idx) else float("nan")


def _forced_rates(forced_rows: dict[int, list[dict]], unforced_rows: list[dict], n_boot: int, seed: int) -> dict:
    """Collision and offroad rates (fast engine, scenario level) under each forced k minus the unforced run with
    the same seeds and rollout count, over the scenarios that had a forced agent; pooled over all (k, scenario)."""
    from niva.sim.control_stats import estimate

    by_id = {r["scenario_id"]: r for r in unforced_rows}
    out: dict[str, Any] = {"tolerance": 0.02, "by_k": {}}
    for field in ("simulated_collision_rate", "simulated_offroad_rate"):
        diffs, groups = [], []
        for _, rows in sorted(forced_rows.items()):
            for r in rows:
                if r["scenario_id"] in by_id:
                    diffs.append(float(r[field]) - float(by_id[r["scenario_id"]][field]))
                    groups.append(r["scenario_id"])
        short = field.replace("simulated_", "")
        out[f"{short}_difference"] = estimate(_mean_of(np.asarray(diffs)), groups, n_boot, seed,
                                              unit_n="(k, scenario) pairs")
        out[f"{short}_unforced"] = float(np.mean([r[field] for r in unforced_rows])) if unforced_rows else None
        for k, rows in sorted(forced_rows.items()):
            dk = [float(r[field]) - float(by_id[r["scenario_id"]][field]) for r in rows if r["scenario_id"] in by_id]
            out["by_k"].setdefault(str(k), {})[f"{short}_difference"] = float(np.mean(dk)) if dk else None
            out["by_k"][str(k)]["n_scenarios"] = len(dk)
    return out


def _targets(doc: dict) -> dict:
    from niva.sim.control_measures import TARGETS

    out = {}
    for name, target in TARGETS.items():
        v = (doc.get(name) or {}).get("value")
        out[name] = {"target": f">= {target}", "value": v, "met": None if v is None else bool(v >= target)}
    u, i = doc.get("realism_unconditioned"), doc.get("realism_inferred_latents")
    if u and i and u["value"] is not None and i["value"] is not None:
        out["realism_inferred_above_unconditioned"] = {"target": "realism(inferred latents) > realism(unconditioned)",
                                                       "value": i["value"] - u["value"], "met": i["value"] > u["value"]}
        du, di = u["min_ade"]["value"], i["min_ade"]["value"]
        out["min_ade_inferred_below_unconditioned"] = {"target": "minADE(inferred latents) < minADE(unconditioned)",
                                                       "value": di - du, "met": di < du}
    rates = doc.get("forced_intention_rates")
    if rates:
        for short in ("collision_rate", "offroad_rate"):
            v = rates[f"{short}_difference"]["value"]
            out[f"forced_{short}_within_0.02"] = {"target": "|forced - unconditioned| <= 0.02", "value": v,
                                                  "met": None if v is None else bool(abs(v) <= 0.02)}
    return out


# ================================================================================================ outputs


def _fmt(e: dict | None, digits: int = 3) -> str:
    if not e or e.get("value") is None:
        return "-"
    ci = e.get("ci95")
    s = f"{e['value']:.{digits}f}"
    return s + (f" [{ci[0]:.{digits}f}, {ci[1]:.{digits}f}]" if ci else "")


def _n(e: dict | None) -> str:
    return "-" if not e else str(e.get("n", "-"))


def table_markdown(doc: dict) -> str:
    """``table.md``: one row per figure, pooled and per type, with its baseline and target."""
    lines = ["| figure | vehicles + cyclists [95% CI] | n | vehicles | n | cyclists | n | baseline | target | met |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    targets = doc.get("targets", {})

    def row(label, e, baseline="-", target_key=None, digits=3):
        if not e:
            return
        bt = e.get("by_type", {})
        t = targets.get(target_key, {}) if target_key else {}
        met = "-" if not t or t.get("met") is None else ("met" if t["met"] else "**missed**")
        lines.append(f"| {label} | {_fmt(e, digits)} | {_n(e)} | {_fmt(bt.get('vehicle'), digits)} | "
                     f"{_n(bt.get('vehicle'))} | {_fmt(bt.get('cyclist'), digits)} | {_n(bt.get('cyclist'))} | "
                     f"{baseline} | {t.get('target', '-')} | {met} |")

    b = doc.get("baseline_intention_nmi_kmeans")
    row("intention NMI (argmax q(z) vs true intention)", doc.get("intention_nmi"),
        f"k-means end points {_fmt(b)}" if b else "-", "intention_nmi")
    row("... with the labels the model trained with (label where the lane graph reads one, else argmax q(z))",
        doc.get("intention_nmi_training_posterior"))
    ref = doc.get("reference_intention_nmi_log_classifier")
    row("(reference) NMI of the lane-graph label of the log", ref)
    b = doc.get("baseline_style_spearman_mean_speed")
    st = doc.get("style_spearman")
    if st:
        row("style Spearman, s = w . E q(b), w fitted on true style (training)", st,
            f"mean logged speed {_fmt(b)}" if b else "-", "style_spearman")
    row("style Spearman, w = the speed direction (training vehicles)", doc.get("style_spearman_speed_direction"),
        f"mean logged speed {_fmt(b)}" if b else "-")
    row("(reference) style Spearman of boosted trees on the log's summaries, fitted to the true style (training)",
        doc.get("reference_style_spearman_supervised"))
    f = doc.get("forced_intention_success")
    if f:
        row("forced intention: rollouts performing the mapped manoeuvre", f,
            f"unforced, same seeds {_fmt(f.get('chance'))}", "forced_intention_success")
        row("... among rollouts not ending undecided", f.get("among_decided"))
    s = doc.get("style_monotonic_fraction")
    if s:
        row("style sweep: free-flow speed up and headway down monotonically", s, "-", "style_monotonic_fraction")
        row("... free-flow speed monotone", s.get("speed_monotonic_fraction"))
        row("... headway monotone (agents with a leader at every s)", s.get("headway_monotonic_fraction"))
        row("... free-flow speed change per unit s (m/s)", s.get("speed_per_unit_s"), digits=2)
    lines.append("")
    u, i = doc.get("realism_unconditioned"), doc.get("realism_inferred_latents")
    if u and i:
        lines += ["| cost of control (fast engine) | unconditioned | latents of the log | difference (paired) | met |",
                  "|---|---|---|---|---|"]
        t1 = targets.get("realism_inferred_above_unconditioned", {})
        t2 = targets.get("min_ade_inferred_below_unconditioned", {})
        lines.append(f"| realism (metametric), {u.get('rollouts')} rollouts, n={u['n']} scenarios | {_fmt(u, 4)} | "
                     f"{_fmt(i, 4)} | {_fmt(doc.get('realism_inferred_minus_unconditioned'), 4)} | "
                     f"{'met' if t1.get('met') else '**missed**'} |")
        lines.append(f"| minADE (m) | {_fmt(u['min_ade'], 2)} | {_fmt(i['min_ade'], 2)} | "
                     f"{_fmt(doc.get('min_ade_inferred_minus_unconditioned'), 2)} | "
                     f"{'met' if t2.get('met') else '**missed**'} |")
        lines.append(f"| collision rate | {_fmt(u['collision_rate'])} | {_fmt(i['collision_rate'])} | - | - |")
        lines.append(f"| offroad rate | {_fmt(u['offroad_rate'])} | {_fmt(i['offroad_rate'])} | - | - |")
        lines.append("")
    r = doc.get("forced_intention_rates")
    if r:
        lines += ["| forcing intentions (same seeds) | unforced | forced - unforced [95% CI] | n | met (within 0.02) |",
                  "|---|---|---|---|---|"]
        for short, label in (("collision_rate", "collision rate"), ("offroad_rate", "offroad rate")):
            e = r[f"{short}_difference"]
            t = targets.get(f"forced_{short}_within_0.02", {})
            unf = r.get(f"{short}_unforced")
            lines.append(f"| {label} | {'-' if unf is None else f'{unf:.3f}'} | {_fmt(e)} | {e['n']} (k, scenario) | "
                         f"{'-' if t.get('met') is None else ('met' if t['met'] else '**missed**')} |")
        lines.append("")
    fit = doc.get("fit", {})
    if fit.get("mapping"):
        lines.append("Learned intention -> manoeuvre (majority on training; "
                     f"{fit.get('mapping_source', '')}): " + ", ".join(
                         f"k={k}: {m} ({fit['mapping_counts'].get(str(k), 0)} agents, purity "
                         f"{_purity(fit['mapping_purity'].get(str(k)))})"
                         for k, m in enumerate(fit["mapping"])))
        lines.append("")
    c = doc.get("classifier_check")
    if c:
        lines.append(f"Lane-graph classifier on the logged futures vs the true intention: accuracy {c['accuracy']:.3f}"
                     f" ({c['n']} agents), {c['accuracy_decided']:.3f} where it is not undecided "
                     f"(undecided {c['undecided_fraction']:.3f}).")
        lines.append("")
    return "\n".join(lines) + "\n"


def _plain(value: Any) -> Any:
    """numpy scalars / arrays -> Python numbers / lists, recursively (for json)."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    return value


def write_outputs(out: Path, doc: dict) -> dict[str, Path]:
    from niva.atomic import atomic_write_text
    from niva.wosac.report import json_safe

    paths = {"json": atomic_write_text(out / "control.json",
                                       json.dumps(json_safe(_plain(doc)), indent=1, allow_nan=False) + "\n"),
             "table": atomic_write_text(out / "table.md", table_markdown(doc))}
    from niva.jobs.control_study_plot import plot_study

    paths.update(plot_study(out))
    return paths
