"""Ablation jobs: a spec's grid x seeds -> resumable cells -> ``reports/ablations/<job>/`` tables.

A *cell* is one grid point for one seed. Its result is written atomically to ``cells/<cell_key>.json`` as soon as
it is finished, so a killed job continues where it stopped and only ``--force`` recomputes. A cell file carries a
fingerprint of everything that decides its numbers (data, training and evaluation settings, grid point, seed);
a cell whose spec changed since it was computed is recomputed rather than silently reused.

Training is separated from evaluation: ``train.*`` axes (and the seed) pick the model, ``eval.*`` axes only change
how a model is evaluated. The neighbourhood ablation therefore trains once and evaluates six times. Trained models
live in a cache shared by the jobs (``<out>/../_models/<model_key>/``, keyed by a hash of the training inputs), so
jobs whose cells need the very same model (e.g. ``data_ratio: 1.0`` and ``n_blocks: 1`` under the same training
profile) train it once; the provenance records which model each cell used.

The stages themselves (data, training, rollouts, scoring) are the project's own components, called through the
thin adapters of ``niva.jobs.ablation_stages``; this module only schedules, caches and records.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import logging
import shutil
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Protocol

from niva.atomic import atomic_write_text
from niva.jobs import ablation_models, ablation_report
from niva.jobs.ablation_memory import probe_metrics
from niva.jobs.ablation_schedule import Task, call_in_fresh_process, run_tasks
from niva.jobs.ablation_spec import AblationSpec
from niva.jobs.ablation_stages import RealStages, niva_config_for
from niva.jobs.ablation_types import Cell, DataSet, TrainedModel, format_axis_value

log = logging.getLogger(__name__)

CELL_SCHEMA = 1


def plan_cells(spec: AblationSpec) -> list[Cell]:
    """Every combination of the grid's values, for every seed, in the spec's order (seed innermost)."""
    axes = list(spec.grid)
    return [
        Cell(params=tuple(zip(axes, combo)), seed=seed)
        for combo in itertools.product(*(spec.grid[a] for a in axes))
        for seed in spec.seeds
    ]


def _digest(payload: Any) -> str:
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()


def model_fingerprint(spec: AblationSpec, cell: Cell) -> dict[str, Any]:
    """Everything that decides a trained model, resolved: the full ``NivaConfig`` (profile + overrides + axes +
    budget + seed), the data ratio, the training data and the launcher, and (only when set, so that older cache
    entries keep their keys) validation during training and the plateau rule. Resolving it (rather than hashing
    the spec's text) lets jobs share a model whose training inputs are identical, and retrains when a default
    changes."""
    data = dataclasses.asdict(spec.data)
    for not_training in ("val_split", "max_val_scenarios", "workers", "cache_dir"):
        data.pop(not_training)
    config = niva_config_for(spec, cell)
    fingerprint: dict[str, Any] = {
        "config": json.loads(json.dumps(config.hashed_fields())),
        "data_ratio": float(cell.values("train").get("data_ratio", 1.0)),
        "data": data,
        "device": spec.train.device,
        "launcher": spec.train.launcher,
        "isolate": spec.train.isolate,  # changes how peak memory is measured
    }
    if spec.train.validate:
        fingerprint["validate"] = True
    rule = spec.train.plateau_rule()
    if rule is not None:
        fingerprint["early_stop"] = dataclasses.asdict(rule)
    return fingerprint


def model_key(spec: AblationSpec, cell: Cell) -> str:
    """``blocks=1_ratio=1_seed=0_<hash>``: readable in ``ls``, unique per resolved training input."""
    fp = model_fingerprint(spec, cell)
    cfg = fp["config"]
    readable = f"blocks={cfg.get('n_blocks')}_ratio={format_axis_value(fp['data_ratio'])}_seed={cfg.get('seed')}"
    return f"{readable}_{_digest(fp)[:12]}"


def cell_fingerprint(spec: AblationSpec, cell: Cell) -> str:
    """Hash of the model inputs + the evaluation data (split, scenario cap) and settings + the eval-axis values."""
    return _digest({
        "schema": CELL_SCHEMA,
        "model": model_fingerprint(spec, cell),
        "eval_data": {"val_split": spec.data.val_split, "max_val_scenarios": spec.data.max_val_scenarios},
        "eval": dataclasses.asdict(spec.eval),
        "eval_axes": cell.values("eval"),
    })


def evaluation_fingerprint(spec: AblationSpec, cell: Cell, model: TrainedModel) -> str:
    """What decides a cell's evaluation, whichever job asks: the model (and the committed file's hash, where it is
    a committed one), the evaluation data and settings, and the neighbourhood the policy runs with (an eval axis,
    else the model's own ``n_map`` / ``n_agent``). Cells of different jobs with the same fingerprint - the
    1-block cell, the 100 % cell and the neighbourhood cell at the model's own N_map x N_agent - share one
    evaluation (``<out>/../_evals/``)."""
    config = niva_config_for(spec, cell)
    return _digest({
        "schema": CELL_SCHEMA,
        "model": model_fingerprint(spec, cell),
        "model_file": model.info.get("file_sha256"),
        "eval_data": {"val_split": spec.data.val_split, "max_val_scenarios": spec.data.max_val_scenarios},
        "eval": dataclasses.asdict(spec.eval),
        "neighbours": {"n_map": config.n_map, "n_agent": config.n_agent, **cell.values("eval")},
    })


# ----------------------------------------------------------------------------------------------- the stages
class Stages(Protocol):
    """What a job needs from the rest of the project (``niva.jobs.ablation_stages.RealStages`` implements it;
    ``probe_memory`` only for a spec with ``train.memory_probe_steps``)."""

    def prepare_data(self, spec: AblationSpec) -> DataSet: ...

    def train(self, spec: AblationSpec, cell: Cell, data: DataSet, out_dir: Path) -> TrainedModel: ...

    def evaluate(self, spec: AblationSpec, cell: Cell, data: DataSet, model: TrainedModel,
                 work_dir: Path, *, fingerprint: str, force: bool = False) -> dict[str, Any]:
        """The cell's metrics (and ``per_scenario``: scenario id -> metric -> value). ``fingerprint``
        (:func:`cell_fingerprint`) tells partial work of this very cell (a killed job's) from a stale one in
        ``work_dir``."""
        ...


# ----------------------------------------------------------------------------------------------- the runner
@dataclass
class JobResult:
    spec: AblationSpec
    out_dir: Path
    cells: list[dict[str, Any]]  # the cell records, in plan order
    computed: list[str]  # keys of the cells computed in this run
    reused: list[str]  # keys of the cells loaded from a previous run
    data: DataSet | None
    wall_s: float


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def read_cell(path: Path) -> dict[str, Any] | None:
    """A finished cell's record, or None when the file is missing or unreadable (then it is recomputed)."""
    try:
        record = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return record if isinstance(record, dict) and record.get("schema") == CELL_SCHEMA else None


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        value = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return value if isinstance(value, dict) else None


@dataclass
class _Runner:
    """One job's run: where things go and what has been trained in it (shared by its cells and threads)."""

    spec: AblationSpec
    out_dir: Path
    stages: Stages
    data: DataSet
    force: bool
    isolate_evaluation: bool = False  # each evaluation in a fresh process (cells side by side: their own CPU time)
    trained_now: set[str] = dataclasses.field(default_factory=set)

    @property
    def models_dir(self) -> Path:
        return self.out_dir.parent / "_models"

    @property
    def evals_dir(self) -> Path:
        return self.out_dir.parent / "_evals"

    def cached_model(self, cell: Cell) -> TrainedModel | None:
        """The cached record of the cell's model, when it fits (same fingerprint, checkpoint still there)."""
        key = model_key(self.spec, cell)
        if self.force and key not in self.trained_now:
            return None
        stored = _read_json(self.models_dir / key / "model.json")
        if stored is None or stored.get("fingerprint") != _digest(model_fingerprint(self.spec, cell)):
            return None
        checkpoint_gone = stored.get("status") == "ok" and not Path(stored.get("checkpoint") or "").is_file()
        if checkpoint_gone or not ablation_models.file_unchanged(stored):
            return None
        fields = {f.name for f in dataclasses.fields(TrainedModel)}
        return TrainedModel(**{k: v for k, v in stored.items() if k in fields})

    def model(self, cell: Cell) -> tuple[str, TrainedModel, bool, float]:
        """(model key, model, loaded from the cache?, seconds): cached, else the committed checkpoint where the cell
        equals it (``train.reuse_checkpoint``), else trained; then completed with its training record and, when the
        spec asks, its memory probe."""
        t0 = time.perf_counter()
        spec, key = self.spec, model_key(self.spec, cell)
        model_dir = self.models_dir / key
        model = self.cached_model(cell)
        reused = model is not None
        if model is None:
            if self.force:
                shutil.rmtree(model_dir, ignore_errors=True)  # the trainer resumes from last.pt otherwise
            model_dir.mkdir(parents=True, exist_ok=True)
            model = ablation_models.reused_model(spec, cell) if spec.train.reuse_checkpoint else None
            if model is None:
                model = self.stages.train(spec, cell, self.data, model_dir)
            model = ablation_models.with_training_record(spec, cell, model)
        before = model
        probe = model.info.get("memory_probe") or {}
        wanted = spec.train.memory_probe_steps
        if wanted and model.status == "ok" and probe.get("steps") != wanted:
            probe = self.stages.probe_memory(spec, cell, self.data, model_dir / "memory_probe")
            model = dataclasses.replace(model, info={**model.info, "memory_probe": probe})
        if not reused or model is not before:
            record = dataclasses.asdict(model)
            record.update(fingerprint=_digest(model_fingerprint(spec, cell)), finished_at=_now(),
                          inputs=model_fingerprint(spec, cell))
            atomic_write_text(model_dir / "model.json", json.dumps(record, indent=2, default=str))
        if not reused:
            self.trained_now.add(key)
        return key, model, reused, time.perf_counter() - t0

    def evaluate(self, cell: Cell, model: TrainedModel, fingerprint: str) -> tuple[dict[str, Any], dict[str, Any]]:
        """(metrics incl. ``per_scenario``, where they came from): the shared evaluation when another cell with
        the same :func:`evaluation_fingerprint` has one (not under ``--force``), else evaluated here."""
        spec = self.spec
        eval_fp = evaluation_fingerprint(spec, cell, model)
        path = self.evals_dir / f"{eval_fp[:24]}.json"
        stored = None if self.force else _read_json(path)
        if stored is not None and stored.get("fingerprint") == eval_fp:
            return dict(stored["metrics"]), {"fingerprint": eval_fp, "shared_from": stored.get("cell")}
        args = (spec, cell, self.data, model, self.out_dir / "work" / cell.key)
        kwargs = {"fingerprint": fingerprint, "force": self.force}
        if self.isolate_evaluation:
            metrics = call_in_fresh_process(self.stages.evaluate, *args, **kwargs)
        else:
            metrics = self.stages.evaluate(*args, **kwargs)
        atomic_write_text(path, json.dumps({"fingerprint": eval_fp, "cell": f"{spec.name}/{cell.key}",
                                            "finished_at": _now(), "metrics": metrics}, default=str))
        return metrics, {"fingerprint": eval_fp, "shared_from": None}

    def cell(self, cell: Cell, key: str, model: TrainedModel, model_reused: bool, t_model: float) -> dict[str, Any]:
        """Evaluate one cell (unless its model could not be trained) and write its record atomically."""
        t0 = time.perf_counter()
        spec = self.spec
        fingerprint = cell_fingerprint(spec, cell)
        record: dict[str, Any] = {
            "schema": CELL_SCHEMA,
            "job": spec.name,
            "profile": spec.profile,
            "cell_key": cell.key,
            "params": cell.as_dict(),
            "seed": cell.seed,
            "fingerprint": fingerprint,
            "model_key": key,
            "model_reused": model_reused,
            "train": dataclasses.asdict(model),
        }
        metrics: dict[str, Any] = {
            "num_parameters": model.num_parameters,
            "peak_train_memory_mb": model.peak_train_memory_mb,
            "train_wall_s": model.train_wall_s,
        }
        if spec.train.memory_probe_steps:
            metrics.update(probe_metrics(model.info.get("memory_probe")))
        if model.status == "ok":
            t1 = time.perf_counter()
            evaluated, record["evaluation"] = self.evaluate(cell, model, fingerprint)
            record["per_scenario"] = evaluated.pop("per_scenario", None)
            metrics.update(evaluated)
            record["eval_wall_s"] = time.perf_counter() - t1
            record["status"] = "ok"
        else:
            record["eval_wall_s"] = 0.0
            record["status"] = model.status  # e.g. out_of_memory: a measured row, not a crash
        record["metrics"] = metrics
        record["wall_s"] = {"train_or_load": t_model, "eval": record["eval_wall_s"],
                            "total": t_model + time.perf_counter() - t0}
        record["finished_at"] = _now()
        atomic_write_text(self.out_dir / "cells" / f"{cell.key}.json", json.dumps(record, indent=2, default=str))
        return record


def _training_cost(spec: AblationSpec, cell: Cell) -> float:
    """A rough order for the slots (longest training first): optimiser steps, a fine-tuning step weighted as its 8
    candidate rollouts, a block as a quarter of the 1-block model's step."""
    cfg = niva_config_for(spec, cell)
    ratio = float(cell.values("train").get("data_ratio", 1.0))
    steps = cfg.max_steps if cfg.max_steps > 0 else cfg.epochs * 1000 * ratio
    return (steps + 8 * cfg.finetune_steps) * (1 + 0.25 * (cfg.n_blocks - 1))


def _run_side_by_side(runner: _Runner, todo: list[Cell], slots: int, on_record: Callable[[dict[str, Any]], None]
                      ) -> None:
    """The cells on ``slots`` slots (``niva.jobs.ablation_schedule``): one task per distinct model (the longest
    training first; cached and committed models first of all, they take no time), one per cell evaluation after
    its model."""
    spec = runner.spec
    first: dict[str, Cell] = {}
    for cell in todo:
        first.setdefault(model_key(spec, cell), cell)
    tasks: list[Task] = []
    for key, cell in first.items():
        instant = runner.cached_model(cell) is not None or (
            spec.train.reuse_checkpoint and ablation_models.reuse_mismatch(spec, cell) is None)
        tasks.append(Task(f"model:{key}", lambda _, c=cell: runner.model(c),
                          priority=float("inf") if instant else 1.0 + _training_cost(spec, cell)))
    charged: set[str] = set()
    lock = threading.Lock()

    def evaluate(trained: tuple[str, TrainedModel, bool, float], cell: Cell) -> dict[str, Any]:
        key, model, reused, seconds = trained
        with lock:  # the model's time goes to the first of its cells
            t_model = 0.0 if key in charged else seconds
            charged.add(key)
        return runner.cell(cell, key, model, reused, t_model)

    tasks += [Task(f"cell:{cell.key}", lambda trained, c=cell: evaluate(trained, c),
                   needs=f"model:{model_key(spec, cell)}") for cell in todo]
    run_tasks(tasks, slots, lambda task, result: on_record(result) if task.key.startswith("cell:") else None)


def run_job(spec: AblationSpec, out_dir: str | Path, *, stages: Stages | None = None, force: bool = False,
            progress: bool = True, write_reports: bool = True,
            on_cell: Callable[[dict[str, Any]], None] | None = None) -> JobResult:
    """Compute every missing cell of ``spec`` (all of them with ``force``), then write the job's reports. With
    ``schedule.slots`` > 1 trainings and evaluations run side by side (a local executor only: a cluster
    parallelises the rollouts itself)."""
    from niva.progress import progress_bar

    if stages is None:
        stages = RealStages()
    out_dir = Path(out_dir)
    cells_dir = out_dir / "cells"
    cells_dir.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()

    plan = plan_cells(spec)
    records: dict[str, dict[str, Any]] = {}
    todo: list[Cell] = []
    for cell in plan:
        existing = None if force else read_cell(cells_dir / f"{cell.key}.json")
        if existing is not None and existing.get("fingerprint") == cell_fingerprint(spec, cell) \
                and ablation_models.file_unchanged(existing.get("train") or {}):
            records[cell.key] = existing
        else:
            if existing is not None:
                log.warning("cell %s: the spec or its checkpoint changed since it was computed; recomputing",
                            cell.key)
            todo.append(cell)
    reused = [c.key for c in plan if c.key in records]
    if reused:
        log.info("%s: %d of %d cells already finished (use --force to recompute)", spec.name, len(reused), len(plan))

    data = stages.prepare_data(spec)  # cheap when the data exists; its manifest goes into provenance
    data = ablation_models.with_validation_cache(spec, data)
    distributed = bool(getattr(getattr(stages, "executor", None), "distributed", False))
    slots = 1 if distributed else spec.schedule.slots
    runner = _Runner(spec, out_dir, stages, data, force, isolate_evaluation=slots > 1)
    computed: list[str] = []
    bar = progress_bar(total=len(todo), desc=f"ablation {spec.name}", unit="cell", disable=not progress or not todo)

    def finished(record: dict[str, Any]) -> None:
        records[record["cell_key"]] = record
        computed.append(record["cell_key"])
        bar.update(1)
        if on_cell is not None:
            on_cell(record)

    try:
        if slots > 1 and len(todo) > 1:
            _run_side_by_side(runner, todo, slots, finished)
        else:
            for cell in todo:
                bar.set_postfix_str(cell.key)
                key, model, model_reused, t_model = runner.model(cell)
                finished(runner.cell(cell, key, model, model_reused, t_model))
    finally:
        bar.close()

    result = JobResult(spec=spec, out_dir=out_dir, cells=[records[c.key] for c in plan], computed=computed,
                       reused=reused, data=data, wall_s=time.perf_counter() - start)
    if write_reports:
        ablation_report.write_reports(result)
    return result


def finished_cells(spec: AblationSpec, out_dir: str | Path) -> Iterator[tuple[Cell, dict[str, Any] | None]]:
    """Each planned cell with its up-to-date record (None when it still has to run): for ``--list``."""
    cells_dir = Path(out_dir) / "cells"
    for cell in plan_cells(spec):
        record = read_cell(cells_dir / f"{cell.key}.json")
        ok = record is not None and record.get("fingerprint") == cell_fingerprint(spec, cell) \
            and ablation_models.file_unchanged(record.get("train") or {})
        yield cell, record if ok else None
