"""A model's training memory, measured the same way for every cell: a few steps on fixed batches, in fresh processes.

Why not only the training run's own figure (``TrainedModel.peak_train_memory_mb``): that is a maximum over every
batch of a run - runs of different lengths see different batches - on whatever device it trained, and a model
reused from a committed checkpoint was never trained here. The probe gives every cell of a job the same batches
(the first ``steps`` of the seed's data order, teacher-forced, then as many closed-loop fine-tuning steps when the
config fine-tunes: both kinds of step, since fine-tuning rolls the model out and holds more activations) and
measures them with the trainer's own ``niva.memory.PeakMemory``: on CPU the peak-RSS rise of a step above the RSS
before it (in a fresh process, so the heap has not grown for an earlier model), and, where a GPU is present,
``torch.cuda.max_memory_allocated`` (absolute: weights, gradients, optimiser state, activations). Weights do not
change memory, so a fresh model of the cell's config stands for the trained one.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

from niva.jobs.ablation_schedule import call_in_fresh_process


def probe_config(config: Any, steps: int) -> Any:
    """The cell's config with a ``steps``-step schedule (and as many fine-tuning steps if it fine-tunes), no
    validation and no intermediate checkpoints."""
    return config.replace(max_steps=steps, finetune_steps=steps if config.finetune_steps > 0 else 0,
                          warmup_steps=1, eval_every=10**9, checkpoint_every=10**9)


def _probe(config: Any, train_cache: str, data_ratio: float, out_dir: str, device: str) -> dict[str, Any]:
    """One probe run in this (fresh) process; out of memory is a measured result."""
    import torch

    from niva.model.train import train

    try:
        result = train(config, train_cache=train_cache, out_dir=out_dir, data_ratio=data_ratio, device=device,
                       progress=False, eval_initial=False, tensorboard=False, threads=1)
    except (torch.OutOfMemoryError, MemoryError) as exc:
        peak = torch.cuda.max_memory_allocated(device) / 2**20 if device.startswith("cuda") else None
        return {"device": device, "status": "out_of_memory", "peak_mb": peak, "error": str(exc)[:300]}
    gpu = torch.cuda.get_device_name(0) if device.startswith("cuda") else None
    return {"device": device, "status": "ok", "peak_mb": result.peak_memory_bytes / 2**20,
            "measure": result.peak_memory_kind, "steps": result.steps, "gpu": gpu}


def probe_train_memory(config: Any, train_cache: str, *, data_ratio: float, out_dir: Path, steps: int,
                       devices: tuple[str, ...] | None = None) -> dict[str, Any]:
    """``{"cpu": {...}, "cuda": {...} | None, "steps": n}``: the probe on CPU and, where CUDA is available, on the
    GPU (``devices`` picks: the paper-size model's CPU steps take minutes), each in a fresh process; the probe's
    files are removed afterwards."""
    import torch

    cfg = probe_config(config, steps)
    out: dict[str, Any] = {"steps": steps, "finetune_steps": cfg.finetune_steps, "batch_size": cfg.batch_size,
                           "cpu": None, "cuda": None}
    if devices is None:
        devices = ("cpu", "cuda") if torch.cuda.is_available() else ("cpu",)
    try:
        for device in devices:
            out[device] = call_in_fresh_process(_probe, cfg, train_cache, data_ratio, str(out_dir / device), device)
    finally:
        shutil.rmtree(out_dir, ignore_errors=True)
    return out


def probe_metrics(probe: dict[str, Any] | None) -> dict[str, float | None]:
    """The table's two memory columns from a probe record (None where not measured or out of memory)."""
    def peak(device: str) -> float | None:
        rec = (probe or {}).get(device)
        return float(rec["peak_mb"]) if rec and rec.get("status") == "ok" and rec.get("peak_mb") is not None else None

    return {"probe_peak_rss_mb": peak("cpu"), "probe_peak_gpu_mb": peak("cuda")}
