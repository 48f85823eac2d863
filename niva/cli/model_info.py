"""``niva model-info``: NIVA's parameter count per module and in total (for a config or a checkpoint)."""

from __future__ import annotations

import argparse
import json


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", metavar="FILE", help="YAML of NivaConfig fields (default: the paper defaults)")
    parser.add_argument("--profile", choices=("paper", "cpu", "tiny"), default="paper", help="base configuration")
    parser.add_argument("--checkpoint", metavar="PATH", help="read the config from a trained checkpoint instead")
    parser.add_argument("--json", action="store_true", help="machine-readable output")


def run(args: argparse.Namespace) -> int:
    from niva.jobs.model_info import model_info

    info = model_info(profile=args.profile, config=args.config, checkpoint=args.checkpoint)
    cfg, counts, total = info.config, info.counts, info.total
    if args.json:
        print(json.dumps({"total": total, "modules": counts, "config": cfg.to_dict()}, indent=1))
        return 0
    width = max(len(k) for k in counts)
    print(f"NIVA  d_model={cfg.d_model}  temporal_layers={cfg.n_temporal_layers}  blocks={cfg.n_blocks}  "
          f"K={cfg.num_intentions}  style_dim={cfg.style_dim}  n_map={cfg.n_map}  n_agent={cfg.n_agent}")
    for k, v in sorted(counts.items(), key=lambda kv: -kv[1]):
        print(f"  {k:<{width}}  {v:>10,}  {100 * v / total:5.1f} %")
    print(f"  {'total':<{width}}  {total:>10,}")
    return 0
