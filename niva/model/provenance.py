"""Where a checkpoint came from, and whether it fits the data and code it is used with.

A training run records its *provenance* (command, config and its fingerprint, the training data's fingerprint,
git commit, steps, wall time, machine, final validation NLL) in the checkpoint and in ``summary.json``; ``export``
writes a small weights-only copy plus a ``.provenance.json`` beside it - the shipped default checkpoint
(``models/niva_cpu.pt``) is one. ``check_fits`` refuses a checkpoint whose recorded data fingerprint differs from
the data set it is about to be evaluated on (e.g. a synthetic set of another generator version), or whose config
is no longer the profile it claims to be, with a message that says how to retrain.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
from pathlib import Path
from typing import Any

import torch

from niva.atomic import atomic_write_text, atomic_write_with
from niva.errors import NivaError
from niva.model.checkpoint import read_state
from niva.model.config import SAMPLING_FIELDS, NivaConfig

SHIPPED_CHECKPOINT = Path(__file__).resolve().parents[2] / "models" / "niva_cpu.pt"
DEFAULT_CPU_CHECKPOINT = Path("checkpoints/niva_cpu/last.pt")  # where `niva train --profile cpu` leaves its last step
# Fields that change how a run is executed or logged, never the trained function.
RUN_ONLY_FIELDS = frozenset({"checkpoint_every", "eval_every", "eval_scenarios", "log_every", "num_workers",
                             "n_map", "n_agent"}) | SAMPLING_FIELDS
RETRAIN = "retrain it with `make train` (about {minutes} min on 2 cores) or pass --checkpoint PATH"


class CheckpointMismatch(ValueError, NivaError):
    """A checkpoint that does not fit the data or the code it is used with."""


def default_checkpoint() -> Path:
    """The default NIVA checkpoint: the shipped ``models/niva_cpu.pt`` (what `make train` reproduces) when the
    checkout has it, else where `niva train --profile cpu` leaves its final checkpoint."""
    return SHIPPED_CHECKPOINT if SHIPPED_CHECKPOINT.is_file() else DEFAULT_CPU_CHECKPOINT


def _sha(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def config_fingerprint(cfg: NivaConfig) -> str:
    """A hash of every field that shapes the trained model (run-time knobs left out)."""
    return _sha({k: v for k, v in cfg.hashed_fields().items() if k not in RUN_ONLY_FIELDS})


def data_fingerprint(data_dir: str | os.PathLike) -> dict[str, Any]:
    """The fingerprint of a data set: a synthetic set's ``manifest.json`` (generator version, seed, profile,
    counts: deterministic, no timestamps), or for a WOMD folder the names and sizes of its training shards."""
    data_dir = Path(data_dir)
    manifest = data_dir / "manifest.json"
    if manifest.is_file():
        m = json.loads(manifest.read_text())
        if m.get("generator") == "niva-synth":
            return {"kind": "synthetic", "sha256": _sha(m), "generator_version": m.get("generator_version"),
                    "profile": m.get("profile"), "seed": m.get("seed"), "counts": m.get("counts"), "manifest": m}
    shards = sorted((p.name, p.stat().st_size) for p in (data_dir / "training").glob("*.tfrecord*")) \
        if (data_dir / "training").is_dir() else []
    return {"kind": "womd", "sha256": _sha(shards), "training_shards": len(shards), "path": str(data_dir)}


def machine() -> dict[str, Any]:
    return {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(), "torch": torch.__version__,
            "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None}


def export(checkpoint: str | os.PathLike, target: str | os.PathLike) -> Path:
    """A weights-only copy of a training checkpoint (model, config, provenance; no optimiser state) at
    ``target``, and its provenance as ``<target stem>.provenance.json``."""
    state = read_state(checkpoint)
    keep = {k: state[k] for k in ("model", "config", "step", "num_parameters", "provenance", "history",
                                  "val_initial", "data_ratio", "num_train_scenarios") if k in state}
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    return _write_exported(keep, target)


def _write_exported(state: dict[str, Any], target: Path) -> Path:
    """``state`` saved at ``target`` and its provenance beside it, with what the file itself adds: the validation
    history, the parameter count and the file's hash (what ``export`` and ``set_sampling_defaults`` write)."""
    atomic_write_with(target, lambda tmp: torch.save(state, tmp))
    prov = {**(state.get("provenance") or {}), "validation_history": state.get("history", []),
            "num_parameters": state.get("num_parameters"),
            "file_sha256": hashlib.sha256(target.read_bytes()).hexdigest()}
    atomic_write_text(provenance_path(target), json.dumps(prov, indent=1, default=str) + "\n")
    return target


def set_sampling_defaults(checkpoint: str | os.PathLike, changes: dict[str, Any], why: str, date: str) -> Path:
    """Rewrite an exported checkpoint's sampling defaults in place (weights, steps and history unchanged) and record
    each change in its provenance (``sampling_changes``: date, field, value, why), the file hash renewed.

    Why: a sampling rule that becomes a default of the CPU profile after a model was trained changes nothing the
    training computed (sampling fields never enter it, nor the config fingerprint), so the shipped file takes it
    without a retraining; ``make train`` then writes the same defaults into a fresh checkpoint itself. Only
    :data:`niva.model.config.SAMPLING_FIELDS` may change."""
    other = sorted(set(changes) - SAMPLING_FIELDS)
    if other:
        raise ValueError(f"{checkpoint}: only sampling fields can change without retraining, not {', '.join(other)}")
    state = read_state(checkpoint)
    cfg = NivaConfig.from_dict(state["config"]).replace(**changes)
    prov = dict(state.get("provenance") or {})
    prov["sampling_changes"] = list(prov.get("sampling_changes") or []) + [
        {"date": date, "field": k, "value": v, "why": why} for k, v in changes.items()]
    prov["config"] = cfg.to_dict()
    return _write_exported({**state, "config": cfg.to_dict(), "provenance": prov}, Path(checkpoint))


def provenance_path(checkpoint: str | os.PathLike) -> Path:
    p = Path(checkpoint)
    return p.with_name(p.stem + ".provenance.json")


def check_fits(checkpoint: str | os.PathLike, data_dir: str | os.PathLike | None = None,
               profile: str | None = None) -> dict[str, Any]:
    """Raise :class:`CheckpointMismatch` if ``checkpoint`` was trained on another data set than ``data_dir`` (when
    both are known) or if its config no longer equals ``NivaConfig.profile(profile)``; returns its provenance."""
    state = read_state(checkpoint)
    prov = dict(state.get("provenance") or {})
    minutes = int(round(float(prov.get("wall_s") or 3600) / 60))
    how = RETRAIN.format(minutes=minutes)
    if profile is not None:
        want = config_fingerprint(NivaConfig.profile(profile))
        have = config_fingerprint(NivaConfig.from_dict(state["config"]))
        if want != have:
            cfg, now = NivaConfig.from_dict(state["config"]).to_dict(), NivaConfig.profile(profile).to_dict()
            diff = sorted(k for k in now if k not in RUN_ONLY_FIELDS and cfg.get(k) != now[k])
            raise CheckpointMismatch(f"{checkpoint}: trained with another '{profile}' config than this code's "
                                     f"(differs in {', '.join(diff[:6])}); {how}")
    recorded = prov.get("data")
    if data_dir is not None and recorded:
        current = data_fingerprint(data_dir)
        if recorded.get("kind") == "synthetic" and current.get("kind") == "womd":
            raise CheckpointMismatch(
                f"{checkpoint}: trained on the synthetic data set, not on WOMD ({data_dir}); train one on WOMD "
                f"(`make train WOMD={data_dir}` or `niva train --womd {data_dir}`) and pass CHECKPOINT=PATH")
        if current.get("kind") == recorded.get("kind") == "synthetic" and current["sha256"] != recorded["sha256"]:
            raise CheckpointMismatch(
                f"{checkpoint}: trained on synthetic data {recorded['sha256']} (generator "
                f"{recorded.get('generator_version')}, profile {recorded.get('profile')}, seed {recorded.get('seed')}) "
                f"but {data_dir} is {current['sha256']} (generator {current.get('generator_version')}, profile "
                f"{current.get('profile')}, seed {current.get('seed')}); {how}")
    return prov
