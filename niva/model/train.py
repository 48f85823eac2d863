"""The one NIVA training loop (variational EM, spec section 6): single process, or DDP under ``torchrun``.

``train(cfg, train_cache=..., val_cache=..., out_dir=...)`` is the Python entry point (``niva train`` and the
ablation jobs call it). Per step: ``loss, logs = model(batch)`` (E-step for z, reparameterised b, emission NLL +
KL_z + KL_b), backward, gradient clipping, AdamW (weight decay on linear-layer weights only), LR warm-up + cosine.

Resumability: the data order is a pure function of (seed, epoch) - ``DistributedSampler`` permutations, the
``data_ratio`` subset fixed by seed - and a checkpoint holds model, optimiser, scheduler, every RNG state and the
step, so ``resume=True`` continues bit-for-bit on the same hardware (tested). Checkpoints and summaries are
written atomically (temp file + rename) by rank 0 only.
"""

from __future__ import annotations

import json
import math
import os
import random
import time
from contextlib import nullcontext
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, DistributedSampler

from niva.atomic import atomic_write_text, atomic_write_with
from niva.data.features import FeatureDataset, NivaBatch, collate
from niva.model.checkpoint import CheckpointError, read_state
from niva.model.config import SAMPLING_FIELDS, ConfigError, NivaConfig
from niva.model.finetune import finetune_loss
from niva.model.niva import Niva

DEFAULT_CPU_CHECKPOINT = Path("checkpoints/niva_cpu/last.pt")
# Fields a resumed run may change (e.g. train longer); anything else must match the checkpoint.
RESUMABLE_CHANGES = frozenset({"max_steps", "epochs", "eval_every", "checkpoint_every", "log_every", "eval_scenarios",
                               "num_workers", "finetune_steps"}) | SAMPLING_FIELDS
LOG_KEYS = ("loss", "nll", "nll_open", "nll_future", "kl_z", "kl_b")


@dataclass
class TrainResult:
    checkpoint_path: str
    num_parameters: int
    steps: int
    wall_s: float
    scenarios_per_s: float
    peak_memory_bytes: int
    peak_memory_kind: str
    val_initial: dict[str, float] = field(default_factory=dict)
    val_final: dict[str, float] = field(default_factory=dict)
    out_dir: str = ""


# ============================================================================================== small pieces


def atomic_torch_save(obj: Any, path: Path) -> None:
    atomic_write_with(path, lambda tmp: torch.save(obj, tmp))


def make_optimizer(model: torch.nn.Module, cfg: NivaConfig) -> torch.optim.AdamW:
    """AdamW with weight decay on the weights of ``nn.Linear`` layers only (not biases, norms, embeddings)."""
    decay_ids = {id(m.weight) for m in model.modules() if isinstance(m, torch.nn.Linear)}
    decay = [p for p in model.parameters() if id(p) in decay_ids and p.requires_grad]
    other = [p for p in model.parameters() if id(p) not in decay_ids and p.requires_grad]
    groups = [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": other, "weight_decay": 0.0}]
    return torch.optim.AdamW(groups, lr=cfg.lr, betas=tuple(cfg.betas))


def lr_factor(step: int, cfg: NivaConfig, total_steps: int) -> float:
    """Multiplier of ``cfg.lr``: linear 0 -> 1 over ``warmup_steps``, then cosine down to ``min_lr / lr`` at
    ``total_steps``; the closed-loop fine-tuning steps after it run at ``finetune_lr``."""
    if step >= total_steps and cfg.finetune_steps > 0:
        return cfg.finetune_lr / cfg.lr
    if cfg.warmup_steps > 0 and step < cfg.warmup_steps:
        return (step + 1) / cfg.warmup_steps
    span = max(1, total_steps - cfg.warmup_steps)
    progress = min(1.0, (step - cfg.warmup_steps) / span)
    floor = cfg.min_lr / cfg.lr
    return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * progress))


def subset_indices(n: int, data_ratio: float, seed: int) -> list[int]:
    """A fixed subset of ``round(ratio * n)`` (at least 1) scenario indices, chosen by ``seed``, in file order."""
    if not 0.0 < data_ratio <= 1.0:
        raise ConfigError(f"data_ratio must be in (0, 1], got {data_ratio}")
    if data_ratio >= 1.0:
        return list(range(n))
    k = max(1, int(round(data_ratio * n)))
    perm = np.random.default_rng(seed).permutation(n)
    return sorted(int(i) for i in perm[:k])


def rng_state() -> dict[str, Any]:
    state = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


class PeakMemory:
    """Peak memory of one training step: ``torch.cuda.max_memory_allocated`` on GPU; on CPU the rise of the
    process's peak RSS (VmHWM, reset through /proc/self/clear_refs) above the RSS before the step."""

    def __init__(self, device: torch.device):
        self.device = device
        self.kind = "cuda_max_memory_allocated" if device.type == "cuda" else "cpu_peak_rss_delta"
        self.peak = 0
        self._base = 0

    @staticmethod
    def _status(key: str) -> int:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(key):
                    return int(line.split()[1]) * 1024
        return 0

    def begin(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(self.device)
            self._base = 0
            return
        try:
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")
            self._base = self._status("VmRSS")
        except OSError:
            self.kind = "unavailable"

    def end(self) -> None:
        if self.device.type == "cuda":
            self.peak = max(self.peak, int(torch.cuda.max_memory_allocated(self.device)))
        elif self.kind != "unavailable":
            self.peak = max(self.peak, self._status("VmHWM") - self._base)


# ============================================================================================== checkpoints


def save_checkpoint(path: Path, model: Niva, optimizer, scheduler, step: int, extra: dict[str, Any]) -> None:
    atomic_torch_save(
        {
            "model": model.state_dict(),
            "optimizer": optimizer.state_dict() if optimizer is not None else None,
            "scheduler": scheduler.state_dict() if scheduler is not None else None,
            "step": step,
            "config": model.cfg.to_dict(),
            "rng": rng_state(),
            "num_parameters": model.num_parameters(),
            **extra,
        },
        path,
    )


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> tuple[Niva, NivaConfig]:
    """``(model in eval mode, config)`` from a checkpoint written by :func:`train`."""
    path = Path(path)
    state = read_state(path, map_location)
    cfg = NivaConfig.from_dict(state["config"])
    model = Niva(cfg)
    missing, unexpected = model.load_state_dict(state["model"], strict=False)
    # checkpoints from before the prior's action skip existed: a zero skip is exactly the old model
    if unexpected or set(missing) - {"action_skip.weight"}:
        raise CheckpointError(f"{path}: not a checkpoint of this NIVA (missing {missing}, unexpected {unexpected}); "
                              "retrain it (`make train`)")
    return model.to(map_location).eval(), cfg


# ============================================================================================== evaluation


def training_loss(model: torch.nn.Module, batch: NivaBatch, **kwargs) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The training objective of one batch (what one optimiser step minimises)."""
    return model(batch, **kwargs)


@torch.no_grad()
def evaluate(model: Niva, loader: Iterable[NivaBatch], device: torch.device, amp: bool = False) -> dict[str, float]:
    """Validation figures, weighted by counts over the whole loader: ``nll`` / ``nll_future`` (closed loop,
    teacher forced, z from the E-step, b = mean of q(b); nats per agent-step, actions in m / rad),
    ``nll_open`` (open-loop prior), ``kl_z`` / ``kl_b`` per agent and ``elbo_per_step`` (NLL + KL per step)."""
    was = model.training
    model.eval()
    sums = {k: 0.0 for k in ("nll", "nll_open", "nll_future", "kl_z", "kl_b")}
    steps = fut = agents = 0.0
    scenes = 0
    try:
        for batch in loader:
            batch = batch.to(device)
            with _autocast(device, amp):
                _, logs = model.loss(batch, sample_style=False)
            s, f, a = float(logs["steps"]), float(logs["future_steps"]), float(logs["agents"])
            sums["nll"] += float(logs["nll"]) * s
            sums["nll_open"] += float(logs["nll_open"]) * s
            sums["nll_future"] += float(logs["nll_future"]) * f
            sums["kl_z"] += float(logs["kl_z"]) * a
            sums["kl_b"] += float(logs["kl_b"]) * a
            steps, fut, agents = steps + s, fut + f, agents + a
            scenes += batch.num_scenes
    finally:
        model.train(was)
    out = {
        "nll": sums["nll"] / max(steps, 1.0),
        "nll_open": sums["nll_open"] / max(steps, 1.0),
        "nll_future": sums["nll_future"] / max(fut, 1.0),
        "kl_z": sums["kl_z"] / max(agents, 1.0),
        "kl_b": sums["kl_b"] / max(agents, 1.0),
        "scenarios": float(scenes),
    }
    out["elbo_per_step"] = out["nll"] + (sums["kl_z"] + sums["kl_b"]) / max(steps, 1.0)
    return out


def _autocast(device: torch.device, amp: bool):
    if amp and device.type == "cuda":
        return torch.autocast("cuda", dtype=torch.bfloat16)
    return nullcontext()


# ============================================================================================== the loop


def _dist_info() -> tuple[int, int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    return world, rank, local


def _open_dataset(source) -> Any:
    """A ``ScenarioCache`` directory path, or any sequence of ``ScenarioArrays`` (tests)."""
    if isinstance(source, (str, os.PathLike)):
        from niva.data.cache import ScenarioCache

        return ScenarioCache(source)
    return source


def train(
    cfg: NivaConfig,
    *,
    train_cache,
    val_cache=None,
    out_dir: str | os.PathLike,
    data_ratio: float = 1.0,
    seed: int | None = None,
    max_steps: int | None = None,
    batch_size: int | None = None,
    resume: bool = False,
    progress: bool = True,
    device: str | None = None,
    eval_initial: bool = True,
    tensorboard: bool = True,
    threads: int | None = None,
    provenance: dict[str, Any] | None = None,
) -> TrainResult:
    """Train NIVA; returns where the checkpoint is and what it cost. ``train_cache`` / ``val_cache``: cache dirs
    (``niva preprocess`` output) or sequences of ``ScenarioArrays``. ``resume=True`` continues from
    ``out_dir/last.pt`` when it exists (same config, data and seed required). ``threads``: PyTorch intra-op
    threads on CPU (default 1: on a shared machine more threads oversubscribe the cores and run many times
    slower; pass 2+ on an idle one). ``provenance``: what made this run (command, data fingerprint, ...;
    ``niva.model.provenance``), completed here with the config fingerprint, steps, wall time, machine and the final
    validation NLL, and stored in the checkpoint and ``summary.json``."""
    seed = cfg.seed if seed is None else seed
    cfg = cfg.replace(seed=seed)
    if max_steps is not None:
        cfg = cfg.replace(max_steps=max_steps)
    if batch_size is not None:
        cfg = cfg.replace(batch_size=batch_size)
    out_dir = Path(out_dir)
    world, rank, local_rank = _dist_info()
    distributed = world > 1
    if distributed and not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    if device is None:
        device = f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu"
    dev = torch.device(device)
    if dev.type == "cpu":
        torch.set_num_threads(threads or 1)
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    is_main = rank == 0

    # ---------------------------------------------------------------- data
    train_set = _open_dataset(train_cache)
    indices = subset_indices(len(train_set), data_ratio, seed)
    if len(indices) < world:
        raise ConfigError(f"{len(indices)} training scenarios for {world} processes")
    features = FeatureDataset(train_set, cfg, indices)
    per_rank = max(1, cfg.batch_size // world)
    sampler = DistributedSampler(features, num_replicas=world, rank=rank, shuffle=True, seed=seed, drop_last=True)
    steps_per_epoch = max(1, len(sampler) // per_rank)
    pretrain_steps = cfg.max_steps if cfg.max_steps > 0 else cfg.epochs * steps_per_epoch
    total_steps = pretrain_steps + cfg.finetune_steps  # closed-loop fine-tuning (if any) after the schedule
    val_loader = None
    if val_cache is not None and is_main:
        val_set = _open_dataset(val_cache)
        n_val = len(val_set) if cfg.eval_scenarios <= 0 else min(cfg.eval_scenarios, len(val_set))
        val_loader = DataLoader(FeatureDataset(val_set, cfg, range(n_val)), batch_size=per_rank, shuffle=False,
                                num_workers=cfg.num_workers, collate_fn=collate)

    # ---------------------------------------------------------------- model, optimiser, schedule
    torch.manual_seed(seed)
    model = Niva(cfg).to(dev)
    optimizer = make_optimizer(model, cfg)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: lr_factor(s, cfg, pretrain_steps))
    step = 0
    resumed_provenance: dict[str, Any] = {}
    history: list[dict[str, Any]] = []
    val_initial: dict[str, float] = {}
    ckpt_path = out_dir / "last.pt"
    if resume and ckpt_path.is_file():
        state = read_state(ckpt_path, dev)
        saved = NivaConfig.from_dict(state["config"])
        differ = sorted(k for k, v in saved.to_dict().items() if cfg.to_dict()[k] != v)
        hard = [k for k in differ if k not in RESUMABLE_CHANGES]
        if hard:
            raise ConfigError(f"{ckpt_path}: resuming with other {', '.join(hard)} than the checkpoint's; "
                             "use the same config/options (or a new --out)")
        if differ and is_main:
            print(f"resuming {ckpt_path} with changed {', '.join(differ)} (the schedule is no longer bit-for-bit "
                  "that of one uninterrupted run)", flush=True)
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        step = int(state["step"])
        history = list(state.get("history", []))
        resumed_provenance = dict(state.get("provenance") or {})
        val_initial = dict(state.get("val_initial", {}))
        set_rng_state(state["rng"])
    train_model = model
    if distributed:
        train_model = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[dev.index] if dev.type == "cuda" else None
        )

    writer = None
    if is_main and tensorboard:
        os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")  # tensorboard imports TensorFlow when installed
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(out_dir / "tb"))
    if is_main:
        out_dir.mkdir(parents=True, exist_ok=True)
        cfg.to_yaml(out_dir / "config.yaml")

    def run_eval(tag_step: int) -> dict[str, float]:
        if val_loader is None:
            return {}
        res = evaluate(model, val_loader, dev, amp=cfg.amp)
        if writer is not None:
            for k, v in res.items():
                writer.add_scalar(f"val/{k}", v, tag_step)
        history.append({"step": tag_step, **{f"val_{k}": v for k, v in res.items()}})
        return res

    if eval_initial and step == 0 and is_main and val_loader is not None:
        rng = rng_state()  # evaluation must not change the training run's random stream
        val_initial = run_eval(0)
        set_rng_state(rng)

    from niva.model.provenance import config_fingerprint, machine

    earlier = resumed_provenance
    prov: dict[str, Any] = {**earlier, **(provenance or {}), "config": cfg.to_dict(),
                            "config_fingerprint": config_fingerprint(cfg), "machine": machine(), "device": str(dev),
                            "world_size": world}
    if earlier.get("command") and earlier.get("command") != prov.get("command"):
        prov["earlier_commands"] = [*earlier.get("earlier_commands", []), earlier["command"]]
    earlier_wall = float(earlier.get("wall_s") or 0.0)

    def checkpoint(at_step: int, wall_s: float | None = None) -> None:
        if is_main:
            prov.update(steps=at_step, batch_size=cfg.batch_size, num_train_scenarios=len(indices),
                        val_final=history[-1] if history else None)
            if wall_s is not None:
                prov["wall_s"] = earlier_wall + wall_s  # all sessions of a resumed run
            save_checkpoint(ckpt_path, model, optimizer, scheduler, at_step,
                            {"history": history, "val_initial": val_initial, "data_ratio": data_ratio,
                             "num_train_scenarios": len(indices), "provenance": prov})

    # ---------------------------------------------------------------- loop
    from tqdm import tqdm

    mem = PeakMemory(dev)
    bar = tqdm(total=total_steps, initial=step, desc="train", unit="step", disable=not (progress and is_main),
               dynamic_ncols=True)
    model.train()
    started = time.time()
    scenes_done = 0
    t_window, s_window = time.time(), 0
    logs_acc: dict[str, float] = {}
    n_acc = 0
    val_last: dict[str, float] = {}
    epoch = step // steps_per_epoch
    try:
        while step < total_steps:
            sampler.set_epoch(epoch)
            order = list(sampler)
            skip = step - epoch * steps_per_epoch
            batches = [order[i * per_rank : (i + 1) * per_rank] for i in range(skip, steps_per_epoch)]
            loader = DataLoader(features, batch_sampler=batches, num_workers=cfg.num_workers, collate_fn=collate,
                                generator=torch.Generator().manual_seed(seed + epoch))
            for batch in loader:
                batch = batch.to(dev)
                mem.begin()
                with _autocast(dev, cfg.amp):
                    if step >= pretrain_steps:  # closed-loop fine-tuning (niva.model.finetune)
                        loss, logs = finetune_loss(model, batch, cfg.finetune_candidates, train_model=train_model,
                                                   constraints=True, target=cfg.finetune_target)
                    else:
                        loss, logs = training_loss(train_model, batch)
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
                optimizer.step()
                scheduler.step()
                mem.end()
                step += 1
                scenes_done += batch.num_scenes * world
                s_window += batch.num_scenes * world
                for k in LOG_KEYS:
                    logs_acc[k] = logs_acc.get(k, 0.0) + float(logs[k])
                n_acc += 1
                if step % cfg.log_every == 0 or step == total_steps:
                    rate = s_window / max(time.time() - t_window, 1e-9)
                    means = {k: v / n_acc for k, v in logs_acc.items()}
                    if writer is not None:
                        for k, v in means.items():
                            writer.add_scalar(f"train/{k}", v, step)
                        writer.add_scalar("train/lr", scheduler.get_last_lr()[0], step)
                        writer.add_scalar("train/grad_norm", float(grad_norm), step)
                        writer.add_scalar("train/scenarios_per_s", rate, step)
                    bar.set_postfix(loss=f"{means['loss']:.3f}", nll=f"{means['nll']:.3f}",
                                    kl_b=f"{means['kl_b']:.2f}", scen_s=f"{rate:.1f}", refresh=False)
                    logs_acc, n_acc = {}, 0
                    t_window, s_window = time.time(), 0
                bar.update(1)
                if step % cfg.eval_every == 0 and step < total_steps:
                    rng = rng_state()
                    val_last = run_eval(step)
                    set_rng_state(rng)
                if step % cfg.checkpoint_every == 0 and step < total_steps:
                    checkpoint(step)
                if step >= total_steps:
                    break
            epoch += 1
    finally:
        bar.close()
    wall = time.time() - started
    rng = rng_state()
    val_last = run_eval(step) if val_loader is not None else val_last
    set_rng_state(rng)
    checkpoint(step, wall)
    result = TrainResult(
        checkpoint_path=str(ckpt_path),
        num_parameters=model.num_parameters(),
        steps=step,
        wall_s=wall,
        scenarios_per_s=scenes_done / max(wall, 1e-9),
        peak_memory_bytes=int(mem.peak),
        peak_memory_kind=mem.kind,
        val_initial=val_initial,
        val_final=val_last,
        out_dir=str(out_dir),
    )
    if is_main:
        summary = {**asdict(result), "config": cfg.to_dict(), "device": str(dev), "world_size": world,
                   "provenance": prov,
                   "batch_size": cfg.batch_size, "num_train_scenarios": len(indices), "data_ratio": data_ratio}
        atomic_write_text(out_dir / "summary.json", json.dumps(summary, indent=1))
    if writer is not None:
        writer.close()
    if distributed:
        dist.barrier()
    return result


# ============================================================================================== data preparation


def ensure_synthetic_cache(data_dir: str | os.PathLike = "data/synth", cache_root: str | os.PathLike = "data/cache/synth",
                           workers: int = 2, splits: Sequence[str] = ("training", "validation")) -> dict[str, Path]:
    """The default data: generate the synthetic WOMD-format set with ``niva synth`` if it is missing, then build
    (or reuse) its preprocessed caches. Returns ``{split: cache_dir}``."""
    import subprocess
    import sys

    from niva.data.cache import preprocess
    from niva.data.womd import expand_paths, split_glob

    data_dir, cache_root = Path(data_dir), Path(cache_root)
    out: dict[str, Path] = {}
    for split in splits:
        try:
            sources = expand_paths(split_glob(data_dir, split))
        except (FileNotFoundError, ValueError):
            sources = []
        if not sources:
            print(f"no synthetic {split} data in {data_dir}: generating it (niva synth)", flush=True)
            subprocess.run([sys.executable, "-m", "niva.cli", "synth", "--out", str(data_dir), "--profile", "default",
                            "--workers", str(workers)], check=True)
            sources = expand_paths(split_glob(data_dir, split))
        target = cache_root / split
        preprocess(sources, target, workers=workers, progress=True)  # incremental: complete shards are reused
        out[split] = target
    return out


def ensure_womd_cache(womd_dir: str | os.PathLike, cache_root: str | os.PathLike, workers: int = 4) -> dict[str, Path]:
    """Preprocess (or reuse) the training and validation splits of a WOMD download."""
    from niva.data.cache import preprocess
    from niva.data.womd import expand_paths, split_glob

    out = {}
    for split in ("training", "validation"):
        target = Path(cache_root) / split
        preprocess(expand_paths(split_glob(womd_dir, split)), target, workers=workers, progress=True)
        out[split] = target
    return out
