"""The ablation job's adapters onto the project's components: data, training, NIVA rollouts, scoring.

Why a separate module: the job framework (``niva.jobs.ablation``) must not know how each component is called,
and the components must not know about ablations. Everything here is a call into the owning module
(``niva.jobs.prepare`` / ``niva.data.womd``, ``niva.model.train``, ``niva.sim.niva_policy`` +
``niva.jobs.rollout_writer``, ``niva.wosac.scoring`` + ``niva.wosac.aggregate``); nothing is re-implemented.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import time
from pathlib import Path
from typing import Any

from niva.devices import resolve_device
from niva.jobs.ablation_budget import scale_budget
from niva.jobs.ablation_spec import AblationSpec
from niva.jobs.ablation_types import Cell, DataSet, TrainedModel


# ------------------------------------------------------------------------------------------------ data
def _split_paths(root: str | os.PathLike, split: str) -> list[str]:
    from niva.data.womd import expand_paths, split_glob

    try:
        return [str(p) for p in expand_paths(split_glob(root, split))]
    except (FileNotFoundError, ValueError):
        return []


def generate_synthetic(spec: AblationSpec) -> dict[str, Any]:
    """The synthetic set of one of the generator's named profiles (every split, exactly as
    ``niva synth --profile P`` makes it, so the folder stays shareable with ``make data``)."""
    from niva.data.synth.writer import PROFILES
    from niva.jobs import prepare

    d = spec.data
    if d.synth_profile not in PROFILES:
        raise ValueError(f"{spec.source}: data.synth_profile: {d.synth_profile!r} is not one of {sorted(PROFILES)}")
    return prepare.generate_synthetic(d.synth_dir, profile=d.synth_profile, seed=d.synth_seed, workers=d.workers)


def default_cache_dir(spec: AblationSpec) -> Path:
    """``data/synth`` -> ``data/cache/synth`` (the cache ``make train`` builds too, so it is shared)."""
    if spec.data.cache_dir:
        return Path(spec.data.cache_dir)
    root = Path(spec.data.synth_dir if spec.data.source == "synth" else spec.data.womd_dir)
    return Path("data") / "cache" / (root.name or "womd")


def prepare_data(spec: AblationSpec) -> DataSet:
    """The job's training and validation shards (the synthetic set is generated on first use) and the training
    cache (built incrementally by ``niva.data.cache.preprocess``: complete shards are reused)."""
    from niva.data.cache import preprocess

    d = spec.data
    root = d.womd_dir if d.source == "womd" else d.synth_dir
    train, val = _split_paths(root, d.train_split), _split_paths(root, d.val_split)
    if d.source == "synth" and (not train or not val):
        generate_synthetic(spec)
        train, val = _split_paths(root, d.train_split), _split_paths(root, d.val_split)
    if not train:
        raise FileNotFoundError(f"{root}: no {d.train_split} shards (*.tfrecord-NNNNN-of-NNNNN)")
    if not val:
        raise FileNotFoundError(f"{root}: no {d.val_split} shards (*.tfrecord-NNNNN-of-NNNNN)")
    cache = default_cache_dir(spec) / d.train_split
    cache_manifest = preprocess([Path(p) for p in train], cache, workers=d.workers, progress=False)
    manifest: dict[str, Any] = {
        "source": d.source, "root": str(root), "train_split": d.train_split, "val_split": d.val_split,
        "train_cache": str(cache), "num_train_scenarios": cache_manifest.get("num_scenarios"),
    }
    if d.source == "synth":
        manifest.update(synth_profile=d.synth_profile, synth_seed=d.synth_seed)
        for name in ("manifest.json", "MANIFEST.json", "synth_manifest.json"):
            if (Path(root) / name).is_file():
                manifest["synth_manifest"] = json.loads((Path(root) / name).read_text())
                break
    manifest["files"] = [{"path": p, "bytes": os.path.getsize(p)} for p in train + val]
    return DataSet(tuple(train), tuple(val), manifest, train_cache=str(cache))


# ------------------------------------------------------------------------------------------------ training
def niva_config_for(spec: AblationSpec, cell: Cell):
    """``NivaConfig.profile(train.profile)`` + ``train.config`` + the cell's train axes + budget + seed, with the
    schedule of a data-ratio cell scaled as ``train.ratio_budget`` says (``niva.jobs.ablation_budget``)."""
    from niva.model.config import ConfigError, NivaConfig

    overrides: dict[str, Any] = dict(spec.train.config)
    overrides.update({k: v for k, v in cell.values("train").items() if k != "data_ratio"})
    if spec.train.max_steps is not None:
        overrides["max_steps"] = spec.train.max_steps
    if spec.train.epochs is not None:
        overrides["epochs"] = spec.train.epochs
    if spec.train.batch_size is not None:
        overrides["batch_size"] = spec.train.batch_size
    overrides["seed"] = cell.seed
    try:
        config = NivaConfig.from_overrides(spec.train.profile, overrides=overrides)
    except ConfigError as exc:
        raise ConfigError(f"{spec.source}: train.config / grid: {exc}") from None
    ratio = float(cell.values("train").get("data_ratio", 1.0))
    return scale_budget(config, ratio, spec.train.ratio_budget)


def _is_out_of_memory(exc: BaseException) -> bool:
    import torch

    return isinstance(exc, (torch.OutOfMemoryError, MemoryError)) or "can't allocate memory" in str(exc)


def train_model(spec: AblationSpec, cell: Cell, data: DataSet, out_dir: Path) -> TrainedModel:
    """Train one model with the cell's overrides through ``niva.model.train.train``.

    Running out of memory is a result, not a crash: the cell is recorded as ``out_of_memory`` with the parameter
    count and (on GPU) the peak memory allocated up to the failure."""
    from niva.model.train import train as train_fn

    if spec.train.launcher:
        return _train_with_launcher(spec, cell, data, out_dir)
    config = niva_config_for(spec, cell)
    data_ratio = float(cell.values("train").get("data_ratio", 1.0))
    device = str(resolve_device(spec.train.device))
    try:
        # resume: a killed job's half-trained model continues from its last checkpoint (same inputs, same dir)
        result = train_fn(config, train_cache=data.train_cache, val_cache=data.val_cache, out_dir=out_dir,
                          data_ratio=data_ratio, seed=cell.seed, device=device, progress=False, eval_initial=False,
                          tensorboard=spec.train.tensorboard, resume=True, early_stop=spec.train.plateau_rule())
    except Exception as exc:  # noqa: BLE001 - only out-of-memory is turned into a result
        if not _is_out_of_memory(exc):
            raise
        return _out_of_memory_result(config, device, exc)
    summary = _read_json(out_dir / "summary.json")
    return TrainedModel(
        checkpoint=str(result.checkpoint_path),
        num_parameters=int(result.num_parameters),
        peak_train_memory_mb=float(result.peak_memory_bytes) / 2**20,
        memory_measure=str(result.peak_memory_kind),
        train_wall_s=float(result.total_wall_s),  # every session: a resumed cell's model cost all of them
        info={"steps": result.steps, "scenarios_per_s": result.scenarios_per_s, "device": device,
              "train_wall_s_this_session": float(result.wall_s),
              "num_train_scenarios": summary.get("num_train_scenarios"), "data_ratio": data_ratio,
              "val_final": result.val_final},
    )


def _read_json(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return {}


def _out_of_memory_result(config, device: str, exc: BaseException) -> TrainedModel:
    import torch

    from niva.model.niva import Niva

    peak = None
    kind = "cpu: out of memory (no peak recorded)"
    if device.startswith("cuda"):
        peak = float(torch.cuda.max_memory_allocated(device)) / 2**20
        kind = "cuda_max_memory_allocated (up to the out-of-memory failure)"
        torch.cuda.empty_cache()
    return TrainedModel(checkpoint="", num_parameters=int(Niva(config).num_parameters()), peak_train_memory_mb=peak,
                        memory_measure=kind, train_wall_s=0.0, info={"error": str(exc)[:500]},
                        status="out_of_memory")


def _train_with_launcher(spec: AblationSpec, cell: Cell, data: DataSet, out_dir: Path) -> TrainedModel:
    """Multi-GPU training: ``<launcher> -m niva.cli train ...`` as a subprocess, read back from summary.json."""
    import shlex
    import subprocess
    import sys

    config = niva_config_for(spec, cell)
    config_path = out_dir / "ablation_config.yaml"
    config.to_yaml(config_path)
    data_ratio = float(cell.values("train").get("data_ratio", 1.0))
    cmd = [*shlex.split(spec.train.launcher), "-m", "niva.cli", "train", "--config", str(config_path),
           "--train-cache", str(data.train_cache), "--out", str(out_dir), "--data-ratio", str(data_ratio),
           "--seed", str(cell.seed), "--resume"]
    if cmd[0] == "python":
        cmd[0] = sys.executable
    proc = subprocess.run(cmd)
    summary = _read_json(out_dir / "summary.json")
    if proc.returncode != 0 or not summary:
        raise RuntimeError(f"training cell {cell.key} failed (exit {proc.returncode}): {shlex.join(cmd)}")
    return TrainedModel(
        checkpoint=str(summary["checkpoint_path"]), num_parameters=int(summary["num_parameters"]),
        peak_train_memory_mb=float(summary["peak_memory_bytes"]) / 2**20,
        memory_measure=str(summary["peak_memory_kind"]),
        train_wall_s=float(summary.get("total_wall_s") or summary["wall_s"]),
        info={"steps": summary.get("steps"), "world_size": summary.get("world_size"),
              "num_train_scenarios": summary.get("num_train_scenarios"), "data_ratio": data_ratio,
              "launcher": shlex.join(cmd)},
    )


# ------------------------------------------------------------------------------------------------ evaluation
def _fresh_work_dir(work_dir: Path, fingerprint: str) -> None:
    """Keep a cell's partial rollouts/scores only if they were made for this very cell (a resumed, killed cell)."""
    marker = work_dir / "_cell_fingerprint"
    if work_dir.exists() and (not marker.is_file() or marker.read_text() != fingerprint):
        shutil.rmtree(work_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    marker.write_text(fingerprint)


def _current_threads() -> int:
    import torch

    return torch.get_num_threads()


def pick_engine(engine: str) -> str:
    """``auto`` means the fast engine (a spec names ``official`` where the reference engine must score)."""
    return "fast" if engine == "auto" else engine


def evaluate_model(spec: AblationSpec, cell: Cell, data: DataSet, model: TrainedModel | None, work_dir: Path,
                   *, fingerprint: str = "", force: bool = False, policy: str = "niva", executor=None) -> dict:
    """Roll the trained NIVA policy out on the validation scenarios (timed by the runner), score, aggregate.

    ``policy`` other than ``niva`` (a registry name, e.g. a baseline) is only for checking this path itself.
    ``executor`` (:mod:`niva.executor`; None: this process / the spec's local workers): where the rollouts and the
    scoring run. The figures are the same bit for bit; under a distributed executor the process CPU time of this
    process says nothing about the rollouts, so ``cpu_ms_per_scenario`` is None there."""
    from niva.jobs.rollout_writer import run_rollouts
    from niva.wosac.aggregate import bucket_values, dataset_means, scenario_buckets
    from niva.wosac.config import load_metrics_config
    from niva.wosac.rollout_folder import read_timing
    from niva.wosac.scoring import score_dataset

    device = str(resolve_device(spec.eval.device))
    if policy == "niva":
        import niva.sim.niva_policy  # noqa: F401 - imported here, not inside the timed CPU window below

        policy_kwargs = {"checkpoint": model.checkpoint, "device": device, **cell.values("eval")}
    else:
        policy_kwargs = {}
    if force and work_dir.exists():
        shutil.rmtree(work_dir)
    _fresh_work_dir(work_dir, fingerprint)
    common = dict(num_rollouts=spec.eval.rollouts, seed=cell.seed, workers=1, batch_size=spec.eval.batch_size,
                  policy_kwargs=policy_kwargs, progress=False, executor=executor)
    distributed = executor is not None and executor.distributed
    if spec.eval.warmup_scenarios:
        # Not timed: first-call costs (allocator growth, kernel selection, CUDA context) are not per-scenario costs.
        shutil.rmtree(work_dir / "warmup", ignore_errors=True)  # a resumed cell warms up again
        run_rollouts(policy, list(data.val_paths), work_dir / "warmup", max_scenarios=spec.eval.warmup_scenarios,
                     **common)
    cpu0 = time.process_time()
    summary = run_rollouts(policy, list(data.val_paths), work_dir, max_scenarios=spec.data.max_val_scenarios,
                           **common)
    # Process CPU time per simulated scenario: on a shared machine the wall-clock ms/scenario moves with other
    # people's load, CPU time (with pinned threads) much less - both are reported.
    cpu_ms = 1000.0 * (time.process_time() - cpu0) / summary.simulated if summary.simulated and not distributed \
        else None
    if summary.failed:
        raise RuntimeError(f"cell {cell.key}: {len(summary.failed)} scenarios' rollouts failed validation: "
                           f"{summary.failed[:3]}")
    timing = read_timing(work_dir)
    if not timing:
        raise RuntimeError(f"cell {cell.key}: no rollouts were produced from {list(data.val_paths)[:3]}")
    ms = [float(t["ms"]) for t in timing.values()]

    engine = pick_engine(spec.eval.engine)
    scored = score_dataset(work_dir / "rollouts", list(data.val_paths), config=spec.eval.metric_config,
                           engine=engine, workers=spec.eval.workers, store_dir=work_dir / "scoring",
                           max_scenarios=len(timing), progress=False, executor=executor)
    if scored.errors:
        raise RuntimeError(f"cell {cell.key}: scoring failed for {len(scored.errors)} scenarios: {scored.errors[:3]}")
    if len(scored.records) != len(timing):
        raise RuntimeError(f"cell {cell.key}: {len(timing)} scenarios rolled out but {len(scored.records)} scored")
    config = load_metrics_config(spec.eval.metric_config)
    out: dict[str, Any] = {k: float(v) for k, v in bucket_values(config, dataset_means(scored.records)).items()}
    # per scenario too: the table's intervals and paired differences resample scenarios (niva.jobs.ablation_stats)
    out["per_scenario"] = {sid: {**values, "ms_per_scenario": float(timing[sid]["ms"]) if sid in timing else None}
                           for sid, values in scenario_buckets(config, scored.records).items()}
    out.update(ms_per_scenario=sum(ms) / len(ms), cpu_ms_per_scenario=cpu_ms,
               num_val_scenarios=len(scored.records), rollouts=spec.eval.rollouts, engine=scored.engine,
               metric_config=str(spec.eval.metric_config),
               score_wall_s=scored.wall_seconds, eval_device=device, rollout_batch_size=spec.eval.batch_size,
               torch_threads=_current_threads())
    return out


def _train_with_threads(spec: AblationSpec, cell: Cell, data: DataSet, out_dir: Path) -> TrainedModel:
    with torch_threads(spec.train.torch_threads):
        return train_model(spec, cell, data, out_dir)


def train_in_fresh_process(spec: AblationSpec, cell: Cell, data: DataSet, out_dir: Path) -> TrainedModel:
    """Train in a spawned child process. Why: on CPU the peak-RSS delta of a training step is only meaningful
    in a process whose heap has not already grown for earlier models (glibc reuses freed memory, so the second
    model trained in one process measured 0 MB here); and a child killed by the kernel's out-of-memory killer
    becomes a recorded cell instead of the end of the job."""
    import multiprocessing
    import signal
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures.process import BrokenProcessPool

    from niva.procs import watch_parent

    ctx = multiprocessing.get_context("spawn")
    # watch_parent: a killed ablation job must not leave its training child running (holding the GPU / RAM)
    with ProcessPoolExecutor(max_workers=1, mp_context=ctx, initializer=watch_parent,
                             initargs=(os.getpid(),)) as pool:
        future = pool.submit(_train_with_threads, spec, cell, data, out_dir)
        try:
            return future.result()
        except BrokenProcessPool:
            codes = [p.exitcode for p in getattr(pool, "_processes", {}).values()]
            if -signal.SIGKILL in codes:
                return _out_of_memory_result(niva_config_for(spec, cell), "cpu", RuntimeError(
                    "the training process was killed (SIGKILL), most likely by the kernel's out-of-memory killer"))
            raise RuntimeError(f"training cell {cell.key}: the training process died (exit codes {codes})") from None


@contextlib.contextmanager
def torch_threads(n: int | None):
    """``torch.set_num_threads(n)`` for the duration (None: leave PyTorch's default). On a shared 2-core box an
    oversubscribed intra-op pool made NIVA rollouts ~17x slower here than one thread, so the quick profile pins it."""
    if n is None:
        yield
        return
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


class RealStages:
    """The default stages of every job: the project's real components. ``executor`` (:mod:`niva.executor`) runs the
    cells' rollouts and scoring (None: this machine, as the spec says); training stays local (or ``torchrun``)."""

    executor = None  # subclasses that do not call __init__ keep the local default

    def __init__(self, executor=None):
        self.executor = executor

    def prepare_data(self, spec: AblationSpec) -> DataSet:
        return prepare_data(spec)

    def train(self, spec: AblationSpec, cell: Cell, data: DataSet, out_dir: Path) -> TrainedModel:
        if spec.train.isolate and not spec.train.launcher:
            return train_in_fresh_process(spec, cell, data, out_dir)
        return _train_with_threads(spec, cell, data, out_dir)

    def probe_memory(self, spec: AblationSpec, cell: Cell, data: DataSet, out_dir: Path) -> dict:
        """The training memory of the cell's model on fixed batches (``niva.jobs.ablation_memory``)."""
        from niva.jobs.ablation_memory import probe_train_memory

        return probe_train_memory(niva_config_for(spec, cell), data.train_cache, out_dir=out_dir,
                                  data_ratio=float(cell.values("train").get("data_ratio", 1.0)),
                                  steps=spec.train.memory_probe_steps)

    def evaluate(self, spec: AblationSpec, cell: Cell, data: DataSet, model: TrainedModel, work_dir: Path,
                 *, fingerprint: str, force: bool = False) -> dict:
        with torch_threads(spec.eval.torch_threads):
            return evaluate_model(spec, cell, data, model, work_dir, fingerprint=fingerprint, force=force,
                                  executor=self.executor)
