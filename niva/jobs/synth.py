"""``niva synth`` as a function: the synthetic WOMD-format data set (real ``Scenario`` protos in WOMD's shard layout).

Explicit counts override the profile's. Deterministic for a seed (same bytes whatever ``workers``), resumable per
shard (complete shards are skipped), atomic writes. See README "Synthetic data".
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class SynthSummary:
    """What a run wrote (the one JSON line ``niva synth`` prints, in this field order)."""

    out: str
    counts: dict[str, int]
    shards: Any
    generated_shards: int
    elapsed_s: float
    scenarios_per_s: float | None


def synth(out: str | os.PathLike, *, profile: str = "default", train: int | None = None, val: int | None = None,
          test: int | None = None, seed: int = 0, workers: int = 1, shard_size: int | None = None,
          overwrite: bool = False, progress: bool = True) -> SynthSummary:
    """Write the training / validation / testing splits of ``profile`` (or the counts given) into ``out``.
    A data set already there made with other parameters raises ``ManifestMismatchError`` unless ``overwrite``."""
    from niva.data.synth.writer import PROFILES, SCENARIOS_PER_SHARD, write_dataset

    prof = PROFILES[profile]
    counts = {
        "training": prof["training"] if train is None else train,
        "validation": prof["validation"] if val is None else val,
        "testing": prof["testing"] if test is None else test,
    }
    if any(c < 0 for c in counts.values()) or (shard_size is not None and shard_size < 1):
        raise ValueError(f"counts must be >= 0 and shard_size >= 1, got {counts}, shard_size {shard_size}")
    manifest = write_dataset(out, counts, seed=seed, profile=profile, workers=max(1, workers), progress=progress,
                             scenarios_per_shard=shard_size or SCENARIOS_PER_SHARD, overwrite=overwrite)
    elapsed = manifest.pop("_elapsed_s")
    generated = manifest.pop("_generated_shards")
    total = sum(manifest["counts"].values())
    return SynthSummary(out=str(out), counts=manifest["counts"], shards=manifest["shards"],
                        generated_shards=generated, elapsed_s=round(elapsed, 1),
                        scenarios_per_s=round(total / elapsed, 1) if generated and elapsed > 0 else None)
