"""Write a synthetic data set in WOMD's layout: sharded TFRecords per split, hidden test futures, latents, manifest.

    DIR/training/training.tfrecord-00000-of-00016      full 91-step scenarios
    DIR/validation/validation.tfrecord-00000-of-00001
    DIR/testing/testing.tfrecord-00000-of-00001         11 history steps only (as WOMD's test split)
    DIR/testing_hidden/testing.tfrecord-00000-of-00001  the same scenarios with all 91 steps (local scoring)
    DIR/latents/{training,validation,testing}.parquet   style, behaviour parameters and intention per track
    DIR/manifest.json                                   counts, seed, profile, options, generator version

A shard is the unit of work and of resumption: its files are written atomically (temp + rename), so a shard whose
files exist is complete and is skipped on a rerun. Every scenario is seeded from (seed, split, index), so the bytes
do not depend on the number of workers or on which shards were already there.
"""

from __future__ import annotations

import json
import math
import multiprocessing
import os
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

from niva.atomic import atomic_write_text, atomic_write_with
from niva.data.synth.assemble import truncate_to_history
from niva.data.synth.generate import GENERATOR_VERSION, TEMPLATE_WEIGHTS, TEMPLATES, generate_scenario
from niva.data.tfrecord import write_records
from niva.errors import NivaError

SPLITS = ("training", "validation", "testing")
HIDDEN_DIR = "testing_hidden"
SCENARIOS_PER_SHARD = 64

PROFILES: dict[str, dict] = {
    # unit tests: seconds
    "tiny": {"training": 16, "validation": 8, "testing": 4,
             "options": {"min_agents": 8, "max_agents": 16, "small_map": True}},
    # `make data` / `make eval-val`: under 2 minutes on 2 cores
    "default": {"training": 1000, "validation": 64, "testing": 32, "options": {"min_agents": 12, "max_agents": 40}},
    # real training experiments (about 2 CPU-hours at 0.1-0.2 s per scenario; use --workers)
    "large": {"training": 50000, "validation": 1000, "testing": 500, "options": {"min_agents": 12, "max_agents": 64}},
    # WOMD-sized scenes for benchmarks (`make bench-scale`): 2.5x longer roads holding ~45-90 sim agents (mean ~60),
    # lane centres written as ~8 m segments as WOMD stores them (~130-350 lane features, mean ~190), ~430 m across;
    # ~1.2 s per scenario to generate
    "womd": {"training": 256, "validation": 128, "testing": 64,
             "options": {"min_agents": 100, "max_agents": 128, "map_scale": 2.5, "lane_segment_m": 8.0}},
}


class ManifestMismatchError(ValueError, NivaError):
    """An output folder already holds a data set made with other parameters (resuming would mix two data sets)."""


def shard_name(split: str, shard: int, num_shards: int) -> str:
    return f"{split}.tfrecord-{shard:05d}-of-{num_shards:05d}"


def num_shards_for(count: int, per_shard: int = SCENARIOS_PER_SHARD) -> int:
    return max(1, math.ceil(count / per_shard))


def shard_indices(count: int, num_shards: int, shard: int) -> range:
    """Contiguous scenario indices of one shard (sizes differ by at most one)."""
    return range(shard * count // num_shards, (shard + 1) * count // num_shards)


def scenario_payload(seed: int, split: str, index: int, options: dict) -> tuple[bytes, bytes | None, list[dict]]:
    """(full scenario bytes, history-only bytes for the test split or None, latent rows)."""
    scenario, rows = generate_scenario(seed, split, index, **options)
    full = scenario.SerializeToString(deterministic=True)
    hist = truncate_to_history(scenario).SerializeToString(deterministic=True) if split == "testing" else None
    for r in rows:
        r["split"] = split
        r["scenario_index"] = index
    return full, hist, rows


@dataclass(frozen=True)
class ShardJob:
    out: str
    split: str
    shard: int
    num_shards: int
    count: int
    seed: int
    options: tuple  # sorted (key, value) pairs, hashable/picklable

    @property
    def paths(self) -> dict[str, Path]:
        name = shard_name(self.split, self.shard, self.num_shards)
        out = Path(self.out)
        p = {"main": out / self.split / name, "latents": out / "latents" / "parts" / f"{name}.parquet"}
        if self.split == "testing":
            p["hidden"] = out / HIDDEN_DIR / name
        return p

    def complete(self) -> bool:
        return all(p.exists() for p in self.paths.values())


def _write_parquet(rows: list[dict], path: Path) -> None:
    import pandas as pd

    atomic_write_with(path, lambda tmp: pd.DataFrame(rows).to_parquet(tmp, index=False))


def run_shard(job: ShardJob) -> tuple[str, int, int]:
    """Generate and write one shard; returns (split, shard, scenarios)."""
    options = dict(job.options)
    fulls, hists, rows = [], [], []
    for index in shard_indices(job.count, job.num_shards, job.shard):
        full, hist, r = scenario_payload(job.seed, job.split, index, options)
        fulls.append(full)
        hists.append(hist)
        rows.extend(r)
    paths = job.paths
    # latents first, the main shard last: the main file's existence marks the shard complete
    _write_parquet(rows, paths["latents"])
    if job.split == "testing":
        write_records(paths["hidden"], fulls)
        write_records(paths["main"], hists)
    else:
        write_records(paths["main"], fulls)
    return job.split, job.shard, len(fulls)


def _manifest(seed: int, profile: str, counts: dict[str, int], shards: dict[str, int], options: dict) -> dict:
    return {
        "generator": "niva-synth",
        "generator_version": GENERATOR_VERSION,
        "seed": seed,
        "profile": profile,
        "counts": counts,
        "shards": shards,
        "options": options,
        "templates": dict(zip(TEMPLATES, TEMPLATE_WEIGHTS)),
        "steps": 91,
        "current_time_index": 10,
        "step_seconds": 0.1,
        "layout": {
            "training": "training/training.tfrecord-*",
            "validation": "validation/validation.tfrecord-*",
            "testing": "testing/testing.tfrecord-* (11 history steps)",
            "testing_hidden": f"{HIDDEN_DIR}/testing.tfrecord-* (91 steps, for local scoring only)",
            "latents": "latents/{split}.parquet",
        },
    }


def write_dataset(
    out: str | os.PathLike,
    counts: dict[str, int],
    seed: int = 0,
    profile: str = "default",
    options: dict | None = None,
    workers: int = 1,
    progress: bool = True,
    scenarios_per_shard: int = SCENARIOS_PER_SHARD,
    overwrite: bool = False,
) -> dict:
    """Generate every missing shard of the data set in ``out``; returns the manifest (also written to disk).

    ``overwrite`` first removes a data set made with other parameters (only the files of this layout).
    """
    out = Path(out)
    options = dict(PROFILES[profile]["options"] if options is None else options)
    counts = {s: int(counts.get(s, 0)) for s in SPLITS}
    shards = {s: num_shards_for(c, scenarios_per_shard) for s, c in counts.items() if c > 0}
    manifest = _manifest(seed, profile, {s: counts[s] for s in shards}, shards, options)
    manifest["scenarios_per_shard"] = scenarios_per_shard
    mpath = out / "manifest.json"
    if mpath.exists():
        old = json.loads(mpath.read_text())
        keys = ("generator_version", "seed", "counts", "shards", "options")
        if any(old.get(k) != manifest[k] for k in keys) and overwrite:
            remove_dataset(out)
        elif any(old.get(k) != manifest[k] for k in keys):
            diff = {k: (old.get(k), manifest[k]) for k in keys if old.get(k) != manifest[k]}
            raise ManifestMismatchError(f"{mpath}: exists with other parameters {diff}; use a new --out folder "
                                        "or `niva synth --overwrite`")
    out.mkdir(parents=True, exist_ok=True)
    jobs = [ShardJob(str(out), s, k, n, counts[s], seed, tuple(sorted(options.items())))
            for s, n in shards.items() for k in range(n)]
    todo = [j for j in jobs if not j.complete()]
    done_scen = sum(len(shard_indices(j.count, j.num_shards, j.shard)) for j in jobs if j.complete())
    total = sum(counts[s] for s in shards)
    from niva.progress import progress_bar

    t0 = time.perf_counter()
    bar = progress_bar(total=total, initial=done_scen, unit="scenario", desc=f"niva synth -> {out}",
                       disable=not progress)
    if workers <= 1:
        for j in todo:
            _, _, n = run_shard(j)
            bar.update(n)
    else:
        # spawn, not fork: callers (eval-val, ablations) may already hold TensorFlow / PyTorch thread pools
        with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as ex:
            futures = [ex.submit(run_shard, j) for j in todo]
            for fut in as_completed(futures):
                _, _, n = fut.result()
                bar.update(n)
    bar.close()
    _merge_latents(out, jobs)
    atomic_write_text(mpath, json.dumps(manifest, indent=2) + "\n")
    manifest["_elapsed_s"] = time.perf_counter() - t0
    manifest["_generated_shards"] = len(todo)
    return manifest


def remove_dataset(out: Path) -> None:
    """Delete the files a previous ``write_dataset`` made in ``out`` (and nothing else)."""
    import shutil

    for sub in (*SPLITS, HIDDEN_DIR, "latents"):
        if (out / sub).is_dir():
            shutil.rmtree(out / sub)
    if (out / "manifest.json").exists():
        (out / "manifest.json").unlink()


def _merge_latents(out: Path, jobs: list[ShardJob]) -> None:
    import pandas as pd

    for split in SPLITS:
        parts = [j.paths["latents"] for j in jobs if j.split == split]
        if not parts:
            continue
        df = pd.concat([pd.read_parquet(p) for p in parts], ignore_index=True)
        atomic_write_with(out / "latents" / f"{split}.parquet", lambda tmp, df=df: df.to_parquet(tmp, index=False))
