"""``niva train`` as a function: NIVA trained by variational EM on the synthetic set, a WOMD download or a cache.

One process, or DDP under ``torchrun --nproc_per_node=G -m niva.cli train``: rank 0 builds the data caches, the
other ranks wait for them. The config is ``NivaConfig.from_overrides(profile, config, flags)``; the data, when no
cache is given, is made first (``niva.jobs.prepare``) and reused after.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from niva.model.train import TrainResult


@dataclass(frozen=True)
class TrainJobResult:
    """``result``: the training loop's; ``exported``: the weights-only copy written, if asked for; ``rank``: this
    process's rank under torchrun (0 alone), so only rank 0 reports."""

    result: "TrainResult"
    exported: Path | None
    rank: int


def train(*, profile: str = "cpu", config: str | os.PathLike | None = None, womd: str | os.PathLike | None = None,
          train_cache: str | os.PathLike | None = None, val_cache: str | os.PathLike | None = None,
          data: str | os.PathLike = "data/synth", cache_root: str | os.PathLike | None = None,
          out: str | os.PathLike | None = None, resume: bool = False, max_steps: int | None = None,
          batch_size: int | None = None, lr: float | None = None, n_blocks: int | None = None,
          n_map: int | None = None, n_agent: int | None = None, data_ratio: float = 1.0, seed: int = 0,
          device: str | None = None, threads: int | None = None, workers: int = 2, progress: bool = True,
          export: str | os.PathLike | None = None, command: str = "niva train") -> TrainJobResult:
    """Train the ``profile`` config with the fields of the YAML ``config`` and the given ``lr`` / ``n_blocks`` /
    ``n_map`` / ``n_agent`` over it, into ``out`` (default ``checkpoints/niva_<profile>``; ``resume`` continues
    from its ``last.pt``). Data: ``train_cache`` (+ ``val_cache``), else ``womd`` or the synthetic set ``data``,
    preprocessed into ``cache_root`` on first use. ``command`` is recorded in the checkpoint's provenance."""
    from niva.jobs.prepare import ensure_synthetic_cache, ensure_womd_cache, training_provenance
    from niva.model.config import NivaConfig
    from niva.model.train import train as train_model

    flags = {"lr": lr, "n_blocks": n_blocks, "n_map": n_map, "n_agent": n_agent}
    cfg = NivaConfig.from_overrides(profile, config_file=config or None,
                                    overrides={k: v for k, v in flags.items() if v is not None})
    rank = int(os.environ.get("RANK", "0"))
    if train_cache:
        caches = (train_cache, val_cache)
    else:
        root = Path(cache_root or ("data/cache/womd" if womd else "data/cache/synth"))
        if rank == 0:  # under torchrun only rank 0 builds data, the others wait
            if womd:
                ensure_womd_cache(womd, root, workers=workers)
            else:
                ensure_synthetic_cache(data, root, workers=workers)
        else:
            _wait_for(root / "training" / "manifest.json", root / "validation" / "manifest.json")
        caches = (root / "training", root / "validation")
    provenance = training_provenance(command, profile=profile, config_file=config, data=womd or data,
                                     train_cache=train_cache, seed=seed, data_ratio=data_ratio)
    result = train_model(cfg, train_cache=caches[0], val_cache=caches[1],
                         out_dir=Path(out or f"checkpoints/niva_{profile}"), data_ratio=data_ratio, seed=seed,
                         max_steps=max_steps, batch_size=batch_size, resume=resume, progress=progress, device=device,
                         threads=threads, provenance=provenance)
    exported = None
    if export:
        from niva.model.provenance import export as export_weights

        exported = export_weights(result.checkpoint_path, export)
    return TrainJobResult(result=result, exported=exported, rank=rank)


def _wait_for(*paths: Path, timeout_s: float = 86400.0) -> None:
    """Block until every path exists (rank 0 writes cache manifests last, atomically)."""
    start = time.time()
    while not all(p.is_file() for p in paths):
        if time.time() - start > timeout_s:
            raise FileNotFoundError(f"waited {timeout_s:.0f} s for rank 0 to build {', '.join(map(str, paths))}")
        time.sleep(5.0)
