"""Where a cell's model comes from besides training it, and what its record keeps about how it was trained.

Why: the reference row of every standard-profile table is a committed model (``train.reuse_checkpoint``: the
ablations' default, ``models/niva_cpu_ablation.pt``, about 40 minutes of CPU training, the shipped default until
2026-12-20), and retraining it for each job would be most of the budget and give a model that differs only by the
machine. :func:`reused_model` hands it out for a cell whose model *is* it - decided by the recorded facts, not by
name: the cell's resolved ``NivaConfig`` has the checkpoint's config fingerprint
(``niva.model.provenance.config_fingerprint``) and its sampling, neighbourhood and validation settings, the same
data ratio, the same synthetic data (fingerprint of its manifest), the same training device, and - where the spec
has a convergence rule - the rule applied to the checkpoint's own validation history would not have ended its
teacher-forced stage before it did. :func:`reuse_mismatch` says which fact differs.

:func:`with_training_record` adds the validation curve (validation NLL by step, from the checkpoint's history) and
where the teacher-forced stage ended and why (``niva.model.early_stop.stop_reason``) to a model's record, for the
cell outputs and the curve plot. :func:`with_validation_cache` builds the validation split's cache that training
validates on (the one ``make train`` uses: ``data/cache/<data>/validation``).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import logging
from pathlib import Path
from typing import Any

from niva.devices import resolve_device
from niva.jobs.ablation_spec import AblationSpec
from niva.jobs.ablation_stages import default_cache_dir, niva_config_for
from niva.jobs.ablation_types import Cell, DataSet, TrainedModel
from niva.model.early_stop import pretrain_end, stop_reason

log = logging.getLogger(__name__)

CURVE_KEYS = ("step", "val_nll", "val_nll_future", "val_elbo_per_step")
# Fields outside the config fingerprint that still change what a reused model would be evaluated or judged with.
COMPARED_RUN_FIELDS = ("n_map", "n_agent", "eval_every", "eval_scenarios")


@functools.lru_cache(maxsize=4)
def file_sha256(path: str) -> str | None:
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except OSError:
        return None


REPO = Path(__file__).resolve().parents[2]


def reuse_path(spec: AblationSpec) -> Path | None:
    """The spec's committed checkpoint (``train.reuse_checkpoint``: relative to the repository, or absolute), None
    if unset."""
    name = spec.train.reuse_checkpoint
    return None if name is None else REPO / name  # an absolute name replaces REPO


def file_unchanged(model: dict[str, Any]) -> bool:
    """False for the record of a model that was a committed file when that file has changed since (a new
    committed model): its cells and evaluations are then recomputed. Trained models record no file hash."""
    recorded = (model.get("info") or {}).get("file_sha256")
    return recorded is None or recorded == file_sha256(str(model.get("checkpoint") or ""))


def reuse_mismatch(spec: AblationSpec, cell: Cell) -> str | None:
    """Why ``cell``'s model is not the spec's committed checkpoint; None when it is."""
    from niva.model.checkpoint import read_state
    from niva.model.config import SAMPLING_FIELDS, NivaConfig
    from niva.model.provenance import config_fingerprint, data_fingerprint

    checkpoint = reuse_path(spec)
    if checkpoint is None:
        return "the spec names no checkpoint to reuse (train.reuse_checkpoint)"
    if spec.train.launcher:
        return "trained through a launcher"
    if spec.data.source != "synth":
        return "the committed checkpoint was trained on the synthetic data only"
    if not Path(checkpoint).is_file():
        return f"{checkpoint} is not in this checkout"
    state = read_state(checkpoint)
    prov = dict(state.get("provenance") or {})
    cfg, committed = niva_config_for(spec, cell), NivaConfig.from_dict(state["config"])
    if config_fingerprint(cfg) != config_fingerprint(committed):
        differ = sorted(k for k, v in cfg.to_dict().items() if committed.to_dict().get(k) != v)
        return f"another model config (differs in {', '.join(differ[:6])})"
    differ = [k for k in sorted(SAMPLING_FIELDS) + list(COMPARED_RUN_FIELDS)
              if getattr(cfg, k) != getattr(committed, k)]
    if differ:
        return f"other sampling / validation settings ({', '.join(differ)})"
    ratio = float(cell.values("train").get("data_ratio", 1.0))
    if ratio != float(state.get("data_ratio", 1.0)):
        return f"data ratio {ratio:g}, the committed model's is {state.get('data_ratio')}"
    recorded = (prov.get("data") or {}).get("sha256")
    current = data_fingerprint(spec.data.synth_dir).get("sha256")
    if recorded is None or recorded != current:
        return f"trained on synthetic data {recorded}, {spec.data.synth_dir} is {current}"
    device = str(resolve_device(spec.train.device))
    if prov.get("device") != device:
        return f"trained on {prov.get('device')}, this cell trains on {device}"
    if cfg.max_steps <= 0 or int(state.get("step", -1)) != cfg.max_steps + cfg.finetune_steps:
        return f"trained {state.get('step')} steps, this cell's schedule is {cfg.max_steps} + {cfg.finetune_steps}"
    rule = spec.train.plateau_rule()
    if rule is not None:
        end = pretrain_end(state.get("history", []), rule, cfg.max_steps)
        if end != cfg.max_steps:
            return f"the plateau rule would have ended its teacher-forced stage at step {end}, not {cfg.max_steps}"
    return None


def reused_model(spec: AblationSpec, cell: Cell) -> TrainedModel | None:
    """The spec's committed checkpoint as this cell's model when :func:`reuse_mismatch` finds no difference, else
    None."""
    from niva.model.checkpoint import read_state

    checkpoint = reuse_path(spec)
    why = reuse_mismatch(spec, cell)
    if why is not None:
        log.debug("cell %s does not reuse %s: %s", cell.key, checkpoint, why)
        return None
    state = read_state(checkpoint)
    prov = dict(state.get("provenance") or {})
    return TrainedModel(
        checkpoint=str(checkpoint),
        num_parameters=int(state.get("num_parameters") or 0),
        peak_train_memory_mb=None,
        memory_measure="not measured here (a committed checkpoint)",
        train_wall_s=float(prov.get("wall_s") or 0.0),
        info={"source": "committed", "file_sha256": file_sha256(str(checkpoint)), "steps": state.get("step"),
              "num_train_scenarios": state.get("num_train_scenarios"), "data_ratio": state.get("data_ratio"),
              "device": prov.get("device"), "val_final": prov.get("val_final"), "trained_by": prov.get("command"),
              "git_commit": prov.get("git_commit"), "config_fingerprint": prov.get("config_fingerprint"),
              "train_wall_s_from": "the committed checkpoint's provenance (trained elsewhere)"},
    )


def with_training_record(spec: AblationSpec, cell: Cell, model: TrainedModel) -> TrainedModel:
    """``model`` with ``info["val_curve"]`` (validation figures by step) and ``info["stop"]`` (where the
    teacher-forced stage ended: plateau or cap, under the spec's rule)."""
    if model.status != "ok" or not model.checkpoint or "val_curve" in model.info:
        return model
    from niva.model.checkpoint import read_state

    history = list(read_state(model.checkpoint).get("history") or [])
    cfg = niva_config_for(spec, cell)
    planned = cfg.max_steps if cfg.max_steps > 0 else int(model.info.get("steps") or 0) - cfg.finetune_steps
    curve = [{k: h[k] for k in CURVE_KEYS if k in h} for h in history]
    info = {**model.info, "val_curve": curve, "stop": stop_reason(history, spec.train.plateau_rule(), planned)}
    return dataclasses.replace(model, info=info)


def with_validation_cache(spec: AblationSpec, data: DataSet) -> DataSet:
    """``data`` with the validation split's cache (built incrementally by ``niva.data.cache.preprocess``) when the
    spec validates during training; unchanged otherwise."""
    if not spec.train.validate or data.val_cache:
        return data
    from niva.data.cache import preprocess

    cache = default_cache_dir(spec) / spec.data.val_split
    preprocess([Path(p) for p in data.val_paths], cache, workers=spec.data.workers, progress=False)
    return dataclasses.replace(data, val_cache=str(cache))


def curve_rows(cells: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (model, validation point) of the models the cells used (a model shared by several cells once,
    under its first cell): for ``curves.csv`` and the curve plot."""
    rows = []
    seen: set[str] = set()
    for rec in cells:
        model = str(rec.get("model_key") or rec["cell_key"])
        if model in seen:
            continue
        seen.add(model)
        info = (rec.get("train") or {}).get("info") or {}
        stop = info.get("stop") or {}
        for point in info.get("val_curve") or []:
            rows.append({"cell_key": rec["cell_key"], "seed": rec["seed"], "model_key": rec.get("model_key"),
                         **{a.split(".", 1)[1]: v for a, v in rec["params"].items()},
                         **point, "pretrain_steps": stop.get("pretrain_steps"), "stop_reason": stop.get("reason")})
    return rows
