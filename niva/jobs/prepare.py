"""Make what a job needs when it is missing: the synthetic data set, the training caches, the default checkpoint.

Why one module: ``make eval-val`` and ``make submit-test`` on a fresh clone, ``niva train`` and the ablations must
run without a manual step, and reuse what an earlier run left. This is the one place that makes these things, with
plain calls in this process (never a ``niva`` subprocess). The layers below never make them: a policy given no
checkpoint raises (``niva.model.checkpoint.CheckpointMissing``), so the jobs call
:func:`ensure_default_checkpoint` before they build one.
"""

from __future__ import annotations

import glob
import logging
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

DEFAULT_SYNTH_DIR = Path("data/synth")
DEFAULT_SYNTH_PROFILE = "default"  # what `make data` writes
DEFAULT_CACHE_ROOT = Path("data/cache/synth")  # its preprocessed caches (shared by `niva train` and the ablations)


# ------------------------------------------------------------------------------------------------ data


def has_shards(data_dir: str | os.PathLike, split: str) -> bool:
    """Whether ``data_dir`` (WOMD layout) holds shards of ``split``."""
    from niva.data.womd import split_glob

    return bool(glob.glob(split_glob(data_dir, split)))


def generate_synthetic(data_dir: str | os.PathLike, *, profile: str = DEFAULT_SYNTH_PROFILE, seed: int = 0,
                       workers: int = 1, progress: bool = True) -> dict[str, Any]:
    """Every split of a synthetic profile, as ``niva synth --out DATA_DIR --profile P --seed S`` writes it (shards
    already there are kept); returns the manifest."""
    from niva.data.synth.writer import PROFILES, write_dataset

    counts = {split: n for split, n in PROFILES[profile].items() if split != "options"}
    return write_dataset(data_dir, counts, seed=seed, profile=profile, workers=max(1, workers), progress=progress)


def ensure_synthetic_data(data_dir: str | os.PathLike, splits: Sequence[str], *, note: str,
                          profile: str = DEFAULT_SYNTH_PROFILE, workers: int = 1, progress: bool = True) -> None:
    """Generate the synthetic set into ``data_dir`` when one of ``splits`` has no shards; ``note`` (the job's line
    saying so) is logged first."""
    if all(has_shards(data_dir, split) for split in splits):
        return
    log.info("%s", note)
    generate_synthetic(data_dir, profile=profile, workers=workers, progress=progress)
    missing = [split for split in splits if not has_shards(data_dir, split)]
    if missing:
        raise FileNotFoundError(f"generating the synthetic {profile!r} profile wrote no {missing[0]} shards into "
                                f"{data_dir}")


def ensure_synthetic_cache(data_dir: str | os.PathLike = DEFAULT_SYNTH_DIR,
                           cache_root: str | os.PathLike = DEFAULT_CACHE_ROOT, workers: int = 2,
                           splits: Sequence[str] = ("training", "validation")) -> dict[str, Path]:
    """The default training data: the synthetic set (generated if missing) and its preprocessed caches, built or
    reused (complete shards are kept). Returns ``{split: cache_dir}``."""
    from niva.data.cache import preprocess
    from niva.data.womd import expand_paths, split_glob

    out: dict[str, Path] = {}
    for split in splits:
        ensure_synthetic_data(data_dir, [split], workers=workers,
                              note=f"no synthetic {split} data in {data_dir}: generating it (niva synth)")
        target = Path(cache_root) / split
        preprocess(expand_paths(split_glob(data_dir, split)), target, workers=workers, progress=True)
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


# ------------------------------------------------------------------------------------------------ checkpoints


def training_provenance(command: str, *, profile: str, data: str | os.PathLike | None,
                        train_cache: str | os.PathLike | None = None, config_file: str | None = None, seed: int = 0,
                        data_ratio: float = 1.0) -> dict[str, Any]:
    """What a training run records about how it was started (``niva.model.train.train`` completes it): the
    command, profile, the data's fingerprint (``data``: a synthetic or WOMD folder) or the cache it read, commit."""
    from niva.git_state import git_state
    from niva.model.provenance import data_fingerprint

    return {"command": command, "profile": profile, "config_file": config_file,
            "data": data_fingerprint(data) if train_cache is None else {"kind": "cache", "path": str(train_cache)},
            "git_commit": git_state().label, "seed": seed, "data_ratio": data_ratio}


def ensure_default_checkpoint(progress: bool = True, data_dir: str | os.PathLike | None = None) -> Path:
    """The default CPU checkpoint: the shipped one, checked against the data it will be evaluated on (``data_dir``,
    a synthetic set; :func:`niva.model.provenance.check_fits` refuses another generator version or a stale config
    with how to retrain), or - in a checkout without it - trained first, exactly as ``make train`` does.

    Why: ``make eval-val`` on a fresh clone must produce NIVA rows without a manual training step, and reuse the
    checkpoint afterwards. A run is complete when its ``summary.json`` exists (written at the very end), so an
    interrupted one is resumed from its last periodic checkpoint, never mistaken for a finished one.
    """
    from niva.model.provenance import SHIPPED_CHECKPOINT, check_fits, default_checkpoint

    if SHIPPED_CHECKPOINT.is_file():
        check_fits(SHIPPED_CHECKPOINT, data_dir, profile="cpu")
        return SHIPPED_CHECKPOINT
    path = default_checkpoint()
    if path.is_file() and (path.parent / "summary.json").is_file():
        check_fits(path, data_dir)
        return path
    what = "resuming the interrupted training" if path.is_file() else "training the default CPU profile first"
    log.info("niva policy: no finished checkpoint at %s; %s (`make train`)", path, what)
    _train_default_profile(path.parent, progress)
    return path


def _train_default_profile(out_dir: Path, progress: bool) -> None:
    """``niva train --profile cpu --resume`` (what ``make train`` runs) in this process, logging what it prints.
    The caller's PyTorch threads and random state are put back afterwards (training pins and seeds its own)."""
    import torch

    from niva.model.config import NivaConfig
    from niva.model.train import rng_state, set_rng_state, train

    command = "niva train --profile cpu --resume" + ("" if progress else " --no-progress")
    caches = ensure_synthetic_cache(DEFAULT_SYNTH_DIR, DEFAULT_CACHE_ROOT)
    threads, rng = torch.get_num_threads(), rng_state()
    try:
        result = train(NivaConfig.profile("cpu"), train_cache=caches["training"], val_cache=caches["validation"],
                       out_dir=out_dir, resume=True, progress=progress,
                       provenance=training_provenance(command, profile="cpu", data=DEFAULT_SYNTH_DIR))
    finally:
        torch.set_num_threads(threads)
        set_rng_state(rng)
    for line in result.report():
        log.info("%s", line)
