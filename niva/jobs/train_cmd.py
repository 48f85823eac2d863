"""``niva train``: train NIVA by variational EM (one process, or DDP: ``torchrun --nproc_per_node=G -m niva.cli train``).

Profiles: ``--profile cpu`` (what ``make train`` runs: a small model on the default synthetic data, minutes on 2
cores) and ``--profile paper`` (the paper's model and schedule, ``configs/niva_paper.yaml``). ``--config FILE``
overrides profile fields; the flags below override both.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from niva.argtypes import float_above, non_negative, positive


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--profile", default="cpu", choices=("cpu", "paper", "tiny"), help="base configuration")
    parser.add_argument("--config", metavar="FILE", help="YAML of NivaConfig fields overriding the profile")
    src = parser.add_mutually_exclusive_group()
    src.add_argument("--womd", metavar="DIR", help="a WOMD download (training/ and validation/ splits); "
                     "preprocessed into --cache-root on first use")
    src.add_argument("--train-cache", metavar="DIR", help="a `niva preprocess` cache of training scenarios")
    parser.add_argument("--val-cache", metavar="DIR", help="a `niva preprocess` cache of validation scenarios")
    parser.add_argument("--data", default="data/synth", metavar="DIR",
                        help="synthetic data dir used when neither --womd nor --train-cache is given (generated if missing)")
    parser.add_argument("--cache-root", metavar="DIR", help="where caches are built (default data/cache/<synth|womd>)")
    parser.add_argument("--out", metavar="DIR", help="run directory: last.pt, tb/, summary.json "
                        "(default checkpoints/niva_<profile>)")
    parser.add_argument("--resume", action="store_true", help="continue from OUT/last.pt (bit-for-bit)")
    parser.add_argument("--max-steps", type=positive, help="optimiser steps (default: the profile's)")
    parser.add_argument("--batch-size", type=positive, help="scenarios per step over all processes")
    parser.add_argument("--lr", type=float_above(0), help="peak learning rate")
    parser.add_argument("--blocks", type=positive, help="adaptive-norm blocks (ablation)")
    parser.add_argument("--n-map", type=non_negative, help="map neighbours per agent-step")
    parser.add_argument("--n-agent", type=non_negative, help="agent neighbours per agent-step")
    parser.add_argument("--data-ratio", type=float_above(0), default=1.0, help="fraction of training scenarios (fixed by --seed)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", help="cpu | cuda | cuda:N (default: cuda when available)")
    parser.add_argument("--threads", type=positive, help="PyTorch CPU threads (default 1; see README)")
    parser.add_argument("--workers", type=positive, default=2, help="processes for data generation / preprocessing")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("--export", metavar="PT", help="also write a weights-only copy with its provenance file "
                        "(`make train` writes the shipped default, models/niva_cpu.pt)")


def run(args: argparse.Namespace) -> int:
    from niva.model.config import NivaConfig
    from niva.model.train import ensure_synthetic_cache, ensure_womd_cache, train

    cfg = NivaConfig.profile(args.profile)
    if args.config:  # only the fields the file names override the profile
        over = NivaConfig.from_yaml(args.config)
        cfg = cfg.replace(**{k: getattr(over, k) for k in _explicit_keys(args.config)})
    changes = {"lr": args.lr, "n_blocks": args.blocks, "n_map": args.n_map, "n_agent": args.n_agent}
    cfg = cfg.replace(**{k: v for k, v in changes.items() if v is not None})
    if args.train_cache:
        train_cache, val_cache = args.train_cache, args.val_cache
    else:
        root = Path(args.cache_root or ("data/cache/womd" if args.womd else "data/cache/synth"))
        if int(os.environ.get("RANK", "0")) == 0:  # under torchrun only rank 0 builds data, the others wait
            if args.womd:
                ensure_womd_cache(args.womd, root, workers=args.workers)
            else:
                ensure_synthetic_cache(args.data, root, workers=args.workers)
        else:
            _wait_for(root / "training" / "manifest.json", root / "validation" / "manifest.json")
        train_cache, val_cache = root / "training", root / "validation"
    out = Path(args.out or f"checkpoints/niva_{args.profile}")
    from niva.model.provenance import data_fingerprint
    from niva.wosac.report import git_commit

    provenance = {"command": " ".join(["niva", *sys.argv[1:]]), "profile": args.profile, "config_file": args.config,
                  "data": data_fingerprint(args.womd or args.data) if not args.train_cache else
                  {"kind": "cache", "path": str(args.train_cache)},
                  "git_commit": git_commit(), "seed": args.seed, "data_ratio": args.data_ratio}
    result = train(cfg, train_cache=train_cache, val_cache=val_cache, out_dir=out, data_ratio=args.data_ratio,
                   seed=args.seed, max_steps=args.max_steps, batch_size=args.batch_size, resume=args.resume,
                   progress=not args.no_progress, device=args.device,
                   threads=args.threads, provenance=provenance)
    if args.export:
        from niva.model.provenance import export

        print(f"exported: {export(result.checkpoint_path, args.export)} (+ provenance json)")
    if int(os.environ.get("RANK", "0")) != 0:
        return 0
    vi, vf = result.val_initial, result.val_final
    print(f"checkpoint: {result.checkpoint_path}")
    print(f"parameters: {result.num_parameters:,}   steps: {result.steps}   wall: {result.wall_s:.1f} s   "
          f"throughput: {result.scenarios_per_s:.2f} scenarios/s   peak memory/batch: "
          f"{result.peak_memory_bytes / 2**20:.1f} MiB ({result.peak_memory_kind})")
    if vi and vf:
        print(f"validation NLL (nats per agent-step): {vi['nll']:.3f} -> {vf['nll']:.3f}   "
              f"future steps: {vi['nll_future']:.3f} -> {vf['nll_future']:.3f}")
    print(json.dumps({"val_initial": vi, "val_final": vf}, indent=None))
    return 0


def _wait_for(*paths: Path, timeout_s: float = 86400.0) -> None:
    """Block until every path exists (rank 0 writes cache manifests last, atomically)."""
    start = time.time()
    while not all(p.is_file() for p in paths):
        if time.time() - start > timeout_s:
            raise FileNotFoundError(f"waited {timeout_s:.0f} s for rank 0 to build {', '.join(map(str, paths))}")
        time.sleep(5.0)


def _explicit_keys(path: str) -> set[str]:
    """Field names written in a YAML config (so a value equal to the paper default still overrides the profile)."""
    import yaml

    data = yaml.safe_load(Path(path).read_text()) or {}
    keys = set()
    for k, v in data.items():
        keys |= set(v) if k in ("model", "train") and isinstance(v, dict) else {k}
    return keys
