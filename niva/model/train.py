"""The one NIVA training loop (variational EM, spec section 6): single process, or DDP under ``torchrun``.

``train(cfg, train_cache=..., val_cache=..., out_dir=...)`` is the Python entry point (``niva train`` and the
ablation jobs call it). Per step: ``loss, logs = model(batch)`` (E-step for z, reparameterised b, emission NLL +
KL_z + KL_b), backward, gradient clipping, AdamW (weight decay on linear-layer weights only), LR warm-up + cosine.
``train`` reads as the loop itself; each step it names (process set-up, data and schedule, resume, one optimiser
step, validation, checkpoint) is a function above it. The data it trains on is made by the jobs
(``niva.jobs.prepare``); a trained model is loaded with ``niva.model.checkpoint.load_checkpoint``.

Resumability: the data order is a pure function of (seed, epoch) - ``DistributedSampler`` permutations, the
``data_ratio`` subset fixed by seed - and a checkpoint holds model, optimiser, scheduler, every RNG state and the
step, so ``resume=True`` continues bit-for-bit on the same hardware (tested). Checkpoints and summaries are
written atomically (temp file + rename) by rank 0 only.
"""

from __future__ import annotations

import itertools
import json
import logging
import math
import os
import random
import time
from contextlib import nullcontext
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, DistributedSampler

from niva.atomic import atomic_write_text, atomic_write_with
from niva.data.features import FeatureDataset, NivaBatch, collate
from niva.memory import PeakMemory
from niva.model.checkpoint import read_state
from niva.model.config import SAMPLING_FIELDS, ConfigError, NivaConfig
from niva.model.early_stop import PlateauRule, pretrain_end
from niva.model.finetune import finetune_loss
from niva.model.niva import Niva
from niva.model.provenance import config_fingerprint, machine
from niva.progress import progress_bar

log = logging.getLogger(__name__)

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
    # every session of the run: ``wall_s`` plus, after a resume, the earlier sessions' time up to their last
    # checkpoint (what a resumed model cost; ``wall_s`` is this process's part only)
    total_wall_s: float = 0.0

    def report(self) -> list[str]:
        """What ``niva train`` prints at the end: the checkpoint, its size and cost, validation NLL before -> after."""
        vi, vf = self.val_initial, self.val_final
        lines = [f"checkpoint: {self.checkpoint_path}",
                 f"parameters: {self.num_parameters:,}   steps: {self.steps}   wall: {self.wall_s:.1f} s"
                 + (f" (all sessions {self.total_wall_s:.1f} s)" if self.total_wall_s > self.wall_s + 0.05 else "")
                 + "   "
                 f"throughput: {self.scenarios_per_s:.2f} scenarios/s   peak memory/batch: "
                 f"{self.peak_memory_bytes / 2**20:.1f} MiB ({self.peak_memory_kind})"]
        if vi and vf:
            lines.append(f"validation NLL (nats per agent-step): {vi['nll']:.3f} -> {vf['nll']:.3f}   "
                         f"future steps: {vi['nll_future']:.3f} -> {vf['nll_future']:.3f}")
        lines.append(json.dumps({"val_initial": vi, "val_final": vf}, indent=None))
        return lines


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


# ============================================================================================== evaluation


def training_loss(model: torch.nn.Module, batch: NivaBatch, **kwargs) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The training objective of one batch (what one optimiser step minimises)."""
    return model(batch, **kwargs)


@torch.no_grad()
def evaluate(model: Niva, loader: Iterable[NivaBatch], device: torch.device, amp: bool = False) -> dict[str, float]:
    """Validation figures, weighted by counts over the whole loader: ``nll`` / ``nll_future`` (closed loop,
    teacher forced, z from the E-step, b = mean of q(b); nats per agent-step, actions in m / rad),
    ``nll_open`` (open-loop prior), ``kl_z`` / ``kl_b`` per agent and ``elbo_per_step`` (NLL + KL per step); with
    the goal lever also ``goal_nll`` (per agent with a goal, scaled goal units)."""
    was = model.training
    model.eval()
    sums = {k: 0.0 for k in ("nll", "nll_open", "nll_future", "kl_z", "kl_b")}
    steps = fut = agents = 0.0
    goal_sum = goal_agents = 0.0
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
            if "goal_nll" in logs:
                goal_sum += float(logs["goal_nll"]) * float(logs["goal_agents"])
                goal_agents += float(logs["goal_agents"])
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
    if goal_agents > 0:
        out["goal_nll"] = goal_sum / goal_agents
    return out


def _autocast(device: torch.device, amp: bool):
    if amp and device.type == "cuda":
        return torch.autocast("cuda", dtype=torch.bfloat16)
    return nullcontext()


# ============================================================================================== the steps


@dataclass(frozen=True)
class _Process:
    """This process's place in the run: its device and rank among ``world`` (1 without ``torchrun``)."""

    device: torch.device
    world: int
    rank: int

    @property
    def is_main(self) -> bool:  # rank 0 evaluates, logs and writes every file
        return self.rank == 0


def _dist_info() -> tuple[int, int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    return world, rank, local


def _start_process(device: str | None, threads: int | None) -> _Process:
    """Join the process group under ``torchrun``, pick the device, pin the CPU threads."""
    world, rank, local_rank = _dist_info()
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    if device is None:
        device = f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu"
    dev = torch.device(device)
    if dev.type == "cpu":
        torch.set_num_threads(threads or 1)
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    return _Process(dev, world, rank)


def _open_dataset(source) -> Any:
    """A ``ScenarioCache`` directory path, or any sequence of ``ScenarioArrays`` (tests)."""
    if isinstance(source, (str, os.PathLike)):
        from niva.data.cache import ScenarioCache

        return ScenarioCache(source)
    return source


@dataclass
class _Data:
    """This process's share of the training set, the schedule it implies, and (rank 0) the validation loader."""

    features: FeatureDataset
    sampler: DistributedSampler
    num_scenarios: int  # training scenarios after the data_ratio subset
    per_rank: int  # scenarios per step and process
    steps_per_epoch: int
    pretrain_steps: int  # the teacher-forced schedule
    total_steps: int  # + closed-loop fine-tuning steps
    val_loader: DataLoader | None

    def epoch_loader(self, epoch: int, step: int, seed: int, num_workers: int) -> DataLoader:
        """The batches of ``epoch`` from ``step`` on: a pure function of (seed, epoch), so a resumed run continues
        with exactly the batches an uninterrupted one would have drawn."""
        self.sampler.set_epoch(epoch)
        order = list(self.sampler)
        skip = step - epoch * self.steps_per_epoch
        batches = [order[i * self.per_rank : (i + 1) * self.per_rank] for i in range(skip, self.steps_per_epoch)]
        return DataLoader(self.features, batch_sampler=batches, num_workers=num_workers, collate_fn=collate,
                          generator=torch.Generator().manual_seed(seed + epoch))


def _load_data(cfg: NivaConfig, train_cache, val_cache, data_ratio: float, proc: _Process) -> _Data:
    train_set = _open_dataset(train_cache)
    indices = subset_indices(len(train_set), data_ratio, cfg.seed)
    if len(indices) < proc.world:
        raise ConfigError(f"{len(indices)} training scenarios for {proc.world} processes")
    features = FeatureDataset(train_set, cfg, indices, labels=cfg.intention_labels == "lane_graph")
    per_rank = max(1, cfg.batch_size // proc.world)
    sampler = DistributedSampler(features, num_replicas=proc.world, rank=proc.rank, shuffle=True, seed=cfg.seed,
                                 drop_last=True)
    steps_per_epoch = max(1, len(sampler) // per_rank)
    pretrain_steps = cfg.max_steps if cfg.max_steps > 0 else cfg.epochs * steps_per_epoch
    val_loader = None
    if val_cache is not None and proc.is_main:
        val_set = _open_dataset(val_cache)
        n_val = len(val_set) if cfg.eval_scenarios <= 0 else min(cfg.eval_scenarios, len(val_set))
        val_loader = DataLoader(FeatureDataset(val_set, cfg, range(n_val)), batch_size=per_rank, shuffle=False,
                                num_workers=cfg.num_workers, collate_fn=collate)
    return _Data(features, sampler, len(indices), per_rank, steps_per_epoch, pretrain_steps,
                 pretrain_steps + cfg.finetune_steps, val_loader)


@dataclass
class _RunState:
    """What a checkpoint carries besides weights, optimiser, scheduler and RNG: where the run is and its record."""

    step: int = 0
    history: list[dict[str, Any]] = field(default_factory=list)  # validation figures by step
    val_initial: dict[str, float] = field(default_factory=dict)
    earlier_provenance: dict[str, Any] = field(default_factory=dict)  # of the sessions before a resume

    @property
    def earlier_wall_s(self) -> float:
        """Wall time of the sessions before a resume, up to the checkpoint this one resumed from."""
        return float(self.earlier_provenance.get("wall_s") or 0.0)


def _resume(path: Path, cfg: NivaConfig, model: Niva, optimizer, scheduler, proc: _Process) -> _RunState:
    """Continue from ``path`` bit for bit: weights, optimiser, scheduler, every RNG state and the step. Only the
    ``RESUMABLE_CHANGES`` fields may differ from the checkpoint's config."""
    state = read_state(path, proc.device)
    saved = NivaConfig.from_dict(state["config"])
    differ = sorted(k for k, v in saved.to_dict().items() if cfg.to_dict()[k] != v)
    hard = [k for k in differ if k not in RESUMABLE_CHANGES]
    if hard:
        raise ConfigError(f"{path}: resuming with other {', '.join(hard)} than the checkpoint's; "
                          "use the same config/options (or a new --out)")
    if differ and proc.is_main:
        log.warning("resuming %s with changed %s (the schedule is no longer bit-for-bit that of one uninterrupted run)",
                    path, ", ".join(differ))
    model.load_state_dict(state["model"])
    optimizer.load_state_dict(state["optimizer"])
    scheduler.load_state_dict(state["scheduler"])
    run = _RunState(step=int(state["step"]), history=list(state.get("history", [])),
                    val_initial=dict(state.get("val_initial", {})),
                    earlier_provenance=dict(state.get("provenance") or {}))
    set_rng_state(state["rng"])
    return run


def _provenance(cfg: NivaConfig, given: dict[str, Any] | None, earlier: dict[str, Any], proc: _Process
                ) -> dict[str, Any]:
    """What made this run (``given``: command, data fingerprint, ...; ``niva.model.provenance``) over the record of
    the earlier sessions, with the config fingerprint, machine and device; steps and NLL are added at each save."""
    prov: dict[str, Any] = {**earlier, **(given or {}), "config": cfg.to_dict(),
                            "config_fingerprint": config_fingerprint(cfg), "machine": machine(),
                            "device": str(proc.device), "world_size": proc.world}
    if earlier.get("command") and earlier.get("command") != prov.get("command"):
        prov["earlier_commands"] = [*earlier.get("earlier_commands", []), earlier["command"]]
    return prov


def _tensorboard(out_dir: Path, enabled: bool):
    if not enabled:
        return None
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")  # tensorboard imports TensorFlow when installed
    from torch.utils.tensorboard import SummaryWriter

    return SummaryWriter(str(out_dir / "tb"))


def _train_step(model: Niva, train_model: torch.nn.Module, batch: NivaBatch, optimizer, scheduler, cfg: NivaConfig,
                device: torch.device, finetune: bool) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """One optimiser step: the teacher-forced objective (or, after the schedule, the closed-loop fine-tuning loss of
    ``niva.model.finetune``), backward, gradient clipping, AdamW, the LR schedule. Returns (logs, grad norm)."""
    with _autocast(device, cfg.amp):
        if finetune:
            loss, logs = finetune_loss(model, batch, cfg.finetune_candidates, train_model=train_model,
                                       constraints=True, target=cfg.finetune_target)
        else:
            loss, logs = training_loss(train_model, batch)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
    optimizer.step()
    scheduler.step()
    return logs, grad_norm


GOAL_ANCHOR_BATCHES = 8  # first training batches whose goals place the goal head's starting means


def _anchor_goals(model: Niva, data: _Data, seed: int, dev: torch.device) -> None:
    """The goal lever (``estep_goal_weight``): start the goal head's means at the k-means centres of the goals of
    the first training batches (``Niva.anchor_goals``), once per run (the flag is saved: a resume skips it), and
    before DistributedDataParallel broadcasts rank 0's weights to the others."""
    if model.goal_head is None or bool(model.goal_anchored):
        return
    first = itertools.islice(data.epoch_loader(0, 0, seed, 0), GOAL_ANCHOR_BATCHES)
    used = model.anchor_goals(batch.to(dev) for batch in first)
    log.info("goal head: %d starting means from the goals of %d agents", model.cfg.num_intentions, used)


def _restart_dead_intentions(model: Niva, cfg: NivaConfig, step: int) -> None:
    """``cfg.intention_reset_every``: restart the intentions no agent took lately (``Niva.reset_dead_intentions``).
    Every process counts its own batches, so the counts are summed first and all restart the same codes alike."""
    if dist.is_available() and dist.is_initialized():
        dist.all_reduce(model.intention_usage)
    dead = model.reset_dead_intentions(torch.Generator().manual_seed(cfg.seed * 100_003 + step))
    if dead:
        log.info("step %d: restarted unused intentions %s", step, dead)


def _validate(model: Niva, data: _Data, cfg: NivaConfig, device: torch.device, writer, run: _RunState,
              step: int) -> dict[str, float]:
    """Validation figures at ``step`` (logged and added to the history; {} without a validation set). The training
    run's random stream is left as it was, so evaluating never changes what is trained."""
    if data.val_loader is None:
        return {}
    rng = rng_state()
    res = evaluate(model, data.val_loader, device, amp=cfg.amp)
    set_rng_state(rng)
    if writer is not None:
        for k, v in res.items():
            writer.add_scalar(f"val/{k}", v, step)
    run.history.append({"step": step, **{f"val_{k}": v for k, v in res.items()}})
    return res


class _TrainLog:
    """The training curves, averaged over ``log_every`` steps: tensorboard scalars and the progress bar."""

    def __init__(self, writer, bar):
        self.writer, self.bar = writer, bar
        self._sums: dict[str, float] = {}
        self._steps = 0
        self._since, self._scenes = time.time(), 0

    def step(self, step: int, logs: dict[str, torch.Tensor], scenes: int, flush: bool, scheduler,
             grad_norm: torch.Tensor) -> None:
        self._scenes += scenes
        for k in LOG_KEYS:
            self._sums[k] = self._sums.get(k, 0.0) + float(logs[k])
        self._steps += 1
        if flush:
            rate = self._scenes / max(time.time() - self._since, 1e-9)
            means = {k: v / self._steps for k, v in self._sums.items()}
            if self.writer is not None:
                for k, v in means.items():
                    self.writer.add_scalar(f"train/{k}", v, step)
                self.writer.add_scalar("train/lr", scheduler.get_last_lr()[0], step)
                self.writer.add_scalar("train/grad_norm", float(grad_norm), step)
                self.writer.add_scalar("train/scenarios_per_s", rate, step)
            self.bar.set_postfix(loss=f"{means['loss']:.3f}", nll=f"{means['nll']:.3f}",
                                 kl_b=f"{means['kl_b']:.2f}", scen_s=f"{rate:.1f}", refresh=False)
            self._sums, self._steps = {}, 0
            self._since, self._scenes = time.time(), 0
        self.bar.update(1)


def _save(path: Path, model: Niva, optimizer, scheduler, run: _RunState, prov: dict[str, Any], cfg: NivaConfig,
          data: _Data, data_ratio: float, wall_s: float | None = None) -> None:
    """The checkpoint of ``run.step`` (rank 0 only), its provenance brought up to date; ``wall_s``: this session's
    wall time so far, added to the earlier sessions' (so a killed run's checkpoint still says what it cost)."""
    prov.update(steps=run.step, batch_size=cfg.batch_size, num_train_scenarios=data.num_scenarios,
                val_final=run.history[-1] if run.history else None)
    if wall_s is not None:
        prov["wall_s"] = run.earlier_wall_s + wall_s  # all sessions of a resume
    save_checkpoint(path, model, optimizer, scheduler, run.step,
                    {"history": run.history, "val_initial": run.val_initial, "data_ratio": data_ratio,
                     "num_train_scenarios": data.num_scenarios, "provenance": prov})


def _end_pretraining_on_plateau(data: _Data, run: _RunState, rule: PlateauRule | None, cfg: NivaConfig,
                                optimizer, scheduler) -> None:
    """At a validation-NLL plateau the teacher-forced stage ends here: fine-tuning and the LR schedule (which read
    ``data.pretrain_steps``) follow from the next step, whose rate is set now as ``LambdaLR`` would have set it."""
    end = pretrain_end(run.history, rule, data.pretrain_steps) if rule is not None else data.pretrain_steps
    if end == data.pretrain_steps:
        return
    data.pretrain_steps, data.total_steps = end, end + cfg.finetune_steps
    for group, base in zip(optimizer.param_groups, scheduler.base_lrs, strict=True):
        group["lr"] = base * lr_factor(scheduler.last_epoch, cfg, end)


# ============================================================================================== the loop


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
    early_stop: PlateauRule | None = None,
) -> TrainResult:
    """Train NIVA; returns where the checkpoint is and what it cost. ``train_cache`` / ``val_cache``: cache dirs
    (``niva preprocess`` output) or sequences of ``ScenarioArrays``. ``resume=True`` continues from
    ``out_dir/last.pt`` when it exists (same config, data and seed required). ``threads``: PyTorch intra-op
    threads on CPU (default 1: on a shared machine more threads oversubscribe the cores and run many times
    slower; pass 2+ on an idle one). ``provenance``: what made this run (command, data fingerprint, ...;
    ``niva.model.provenance``), completed here with the config fingerprint, steps, wall time, machine and the final
    validation NLL, and stored in the checkpoint and ``summary.json``. ``early_stop``: end the teacher-forced
    stage at a validation-NLL plateau (``niva.model.early_stop``; needs ``val_cache``), fine-tuning follows."""
    overrides = {"seed": cfg.seed if seed is None else seed, "max_steps": max_steps, "batch_size": batch_size}
    cfg = cfg.replace(**{k: v for k, v in overrides.items() if v is not None})
    seed = cfg.seed
    out_dir = Path(out_dir)
    ckpt_path = out_dir / "last.pt"
    proc = _start_process(device, threads)
    dev = proc.device
    data = _load_data(cfg, train_cache, val_cache, data_ratio, proc)

    torch.manual_seed(seed)
    model = Niva(cfg).to(dev)
    optimizer = make_optimizer(model, cfg)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: lr_factor(s, cfg, data.pretrain_steps))
    run = _resume(ckpt_path, cfg, model, optimizer, scheduler, proc) if resume and ckpt_path.is_file() else _RunState()
    _end_pretraining_on_plateau(data, run, early_stop, cfg, optimizer, scheduler)  # as a resumed run's history says
    _anchor_goals(model, data, seed, dev)
    train_model = model
    if proc.world > 1:
        train_model = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[dev.index] if dev.type == "cuda" else None)

    writer = _tensorboard(out_dir, proc.is_main and tensorboard)
    if proc.is_main:
        out_dir.mkdir(parents=True, exist_ok=True)
        cfg.to_yaml(out_dir / "config.yaml")
    if eval_initial and run.step == 0 and data.val_loader is not None:
        run.val_initial = _validate(model, data, cfg, dev, writer, run, 0)
    prov = _provenance(cfg, provenance, run.earlier_provenance, proc)

    mem = PeakMemory(dev)
    bar = progress_bar(total=data.total_steps, initial=run.step, desc="train", unit="step",
                       disable=not (progress and proc.is_main), dynamic_ncols=True)
    model.train()
    started = time.time()
    log = _TrainLog(writer, bar)
    scenes_done = 0
    epoch = run.step // data.steps_per_epoch
    try:
        while run.step < data.total_steps:
            for batch in data.epoch_loader(epoch, run.step, seed, cfg.num_workers):
                batch = batch.to(dev)
                mem.begin()
                logs, grad_norm = _train_step(model, train_model, batch, optimizer, scheduler, cfg, dev,
                                              finetune=run.step >= data.pretrain_steps)
                mem.end()
                run.step += 1
                if cfg.intention_reset_every > 0 and run.step < data.pretrain_steps \
                        and run.step % cfg.intention_reset_every == 0:
                    _restart_dead_intentions(model, cfg, run.step)
                scenes_done += batch.num_scenes * proc.world
                log.step(run.step, logs, batch.num_scenes * proc.world, scheduler=scheduler, grad_norm=grad_norm,
                         flush=run.step % cfg.log_every == 0 or run.step == data.total_steps)
                if run.step >= data.total_steps:
                    break
                if run.step % cfg.eval_every == 0:
                    _validate(model, data, cfg, dev, writer, run, run.step)
                    _end_pretraining_on_plateau(data, run, early_stop, cfg, optimizer, scheduler)
                    if run.step >= data.total_steps:  # a plateau without fine-tuning steps: done
                        break
                if run.step % cfg.checkpoint_every == 0 and proc.is_main:
                    _save(ckpt_path, model, optimizer, scheduler, run, prov, cfg, data, data_ratio,
                          wall_s=time.time() - started)
            epoch += 1
    finally:
        bar.close()
    wall = time.time() - started

    val_final = _validate(model, data, cfg, dev, writer, run, run.step)
    if proc.is_main:
        _save(ckpt_path, model, optimizer, scheduler, run, prov, cfg, data, data_ratio, wall_s=wall)
    result = TrainResult(
        checkpoint_path=str(ckpt_path),
        num_parameters=model.num_parameters(),
        steps=run.step,
        wall_s=wall,
        scenarios_per_s=scenes_done / max(wall, 1e-9),
        peak_memory_bytes=int(mem.peak),
        peak_memory_kind=mem.kind,
        val_initial=run.val_initial,
        val_final=val_final,
        out_dir=str(out_dir),
        total_wall_s=run.earlier_wall_s + wall,
    )
    if proc.is_main:
        summary = {**asdict(result), "config": cfg.to_dict(), "device": str(dev), "world_size": proc.world,
                   "provenance": prov, "batch_size": cfg.batch_size, "num_train_scenarios": data.num_scenarios,
                   "data_ratio": data_ratio}
        atomic_write_text(out_dir / "summary.json", json.dumps(summary, indent=1))
    if writer is not None:
        writer.close()
    if proc.world > 1:
        dist.barrier()
    return result
