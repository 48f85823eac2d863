"""``niva train``: train NIVA by variational EM (one process, or DDP:
``torchrun --nproc_per_node=G -m niva.cli train``).

Profiles: ``--profile cpu`` (what ``make train`` runs: a small model on the default synthetic data, minutes on 2
cores) and ``--profile paper`` (the paper's model and schedule, ``configs/niva_paper.yaml``). ``--config FILE``
overrides profile fields; the flags below override both.
"""

from __future__ import annotations

import argparse
import sys

from niva.cli.argtypes import float_above, non_negative, positive


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--profile", default="cpu", choices=("cpu", "paper", "tiny"), help="base configuration")
    parser.add_argument("--config", metavar="FILE", help="YAML of NivaConfig fields overriding the profile")
    src = parser.add_mutually_exclusive_group()
    src.add_argument("--womd", metavar="DIR", help="a WOMD download (training/ and validation/ splits); "
                     "preprocessed into --cache-root on first use")
    src.add_argument("--train-cache", metavar="DIR", help="a `niva preprocess` cache of training scenarios")
    parser.add_argument("--val-cache", metavar="DIR", help="a `niva preprocess` cache of validation scenarios")
    parser.add_argument("--data", default="data/synth", metavar="DIR",
                        help="synthetic data dir used when neither --womd nor --train-cache is given "
                             "(generated if missing)")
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
    parser.add_argument("--data-ratio", type=float_above(0), default=1.0,
                        help="fraction of training scenarios (fixed by --seed)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", help="cpu | cuda | cuda:N (default: cuda when available)")
    parser.add_argument("--threads", type=positive, help="PyTorch CPU threads (default 1; see README)")
    parser.add_argument("--workers", type=positive, default=2, help="processes for data generation / preprocessing")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("--export", metavar="PT", help="also write a weights-only copy with its provenance file "
                        "(`make train` writes the shipped default, models/niva_cpu.pt)")


def run(args: argparse.Namespace) -> int:
    from niva.jobs.train import train

    job = train(profile=args.profile, config=args.config, womd=args.womd, train_cache=args.train_cache,
                val_cache=args.val_cache, data=args.data, cache_root=args.cache_root, out=args.out,
                resume=args.resume, max_steps=args.max_steps, batch_size=args.batch_size, lr=args.lr,
                n_blocks=args.blocks, n_map=args.n_map, n_agent=args.n_agent, data_ratio=args.data_ratio,
                seed=args.seed, device=args.device, threads=args.threads, workers=args.workers,
                progress=not args.no_progress, export=args.export, command=" ".join(["niva", *sys.argv[1:]]))
    if job.exported is not None:
        print(f"exported: {job.exported} (+ provenance json)")
    if job.rank != 0:
        return 0
    for line in job.result.report():
        print(line)
    return 0
