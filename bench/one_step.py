"""One-step diagnosis of a NIVA checkpoint on logged validation scenarios (teacher forced).

For every agent-step of the future (steps 10..89 predicting 11..90), by agent type and speed band: the predicted
mean and standard deviation of each observation component against the logged value (physical units), the
z-score spread (1 = the predicted sigma matches the actual error) and the one-step position error. Shows whether
a closed-loop drift comes from a biased mean, an over-wide sigma, or neither (then: covariate shift).

    python bench/one_step.py --checkpoint models/niva_cpu.pt [--max-scenarios 16] [--out reports/bench/one_step.json]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from niva.atomic import atomic_write_text  # noqa: E402

BANDS = ((0.0, 0.3, "stopped"), (0.3, 3.0, "slow"), (3.0, 8.0, "medium"), (8.0, 1e9, "fast"))
TYPES = {1: "vehicle", 2: "pedestrian", 3: "cyclist"}
COMPONENTS = ("o0", "dy", "dz", "dh")


@torch.no_grad()
def analyse(checkpoint: str, cache: str, max_scenarios: int) -> dict:
    from niva.data.cache import ScenarioCache
    from niva.data.features import collate, scene_features
    from niva.model.actions import world_to_actions
    from niva.model.checkpoint import load_checkpoint

    model, cfg = load_checkpoint(checkpoint)
    data = ScenarioCache(cache)
    rows = {}
    for i in range(min(max_scenarios, len(data))):
        batch = collate([scene_features(data[i], cfg)])
        q_z = model.infer_intention(batch)
        z = q_z.argmax(-1)
        b = model.infer_style(batch)[0]
        pred = model.predict(batch, z, b)
        actions, av = world_to_actions(batch.pose, batch.valid)
        obs, ov = model.observations(actions, av, batch.agent_type)
        target = torch.cat([obs[:, :, 1:], torch.zeros_like(obs[:, :, :1])], 2)
        tv = torch.cat([ov[:, :, 1:], torch.zeros_like(ov[:, :, :1])], 2)
        mean, L = model.emission.marginal(pred.mu, pred.var)
        std = torch.sqrt(torch.diagonal(L @ L.transpose(-1, -2), dim1=-2, dim2=-1))
        scale = model.observation_scale(batch.agent_type)[:, :, None]
        speed = actions[..., 0].abs() / cfg.dt  # speed into step t
        T = batch.pose.shape[2]
        fut = (torch.arange(T) >= 10)[None, None] & tv & batch.agent_mask[..., None]
        for tcode, tname in TYPES.items():
            for lo, hi, bname in BANDS:
                sel = fut & (batch.agent_type[..., None] == tcode) & (speed >= lo) & (speed < hi)
                if not bool(sel.any()):
                    continue
                key = f"{tname}/{bname}"
                r = rows.setdefault(key, {"n": 0, **{f"{c}_{s}": [] for c in COMPONENTS for s in ("err", "std", "z")}})
                r["n"] += int(sel.sum())
                err = ((target - mean) * scale)[sel]
                sd = (std * scale)[sel]
                for j, c in enumerate(COMPONENTS):
                    r[f"{c}_err"].append(err[:, j].numpy())
                    r[f"{c}_std"].append(sd[:, j].numpy())
                    r[f"{c}_z"].append((err[:, j] / sd[:, j]).numpy())
    out = {}
    for key, r in sorted(rows.items()):
        o = {"n": r["n"]}
        for c in COMPONENTS:
            e, s, zz = (np.concatenate(r[f"{c}_{k}"]) for k in ("err", "std", "z"))
            o[c] = {"bias": float(e.mean()), "rmse": float(np.sqrt((e ** 2).mean())), "pred_std": float(np.median(s)),
                    "z_std": float(zz.std())}
        out[key] = o
    return {"checkpoint": checkpoint, "action_space": cfg.action_space, "by_type_speed": out,
            "note": "o0 is dx (displacement space) or dv = dx_t - dx_(t-1) (kinematic space); metres / radians"}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--cache", default=str(ROOT / "data/cache/synth/validation"))
    ap.add_argument("--max-scenarios", type=int, default=16)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    doc = analyse(args.checkpoint, args.cache, args.max_scenarios)
    print(f"{'type/speed':22s} {'n':>6s}  " + "  ".join(f"{c + ' bias/rmse/std/z':>28s}" for c in COMPONENTS))
    for key, o in doc["by_type_speed"].items():
        cells = [f"{o[c]['bias']:+.4f}/{o[c]['rmse']:.4f}/{o[c]['pred_std']:.4f}/{o[c]['z_std']:.2f}"
                 for c in COMPONENTS]
        print(f"{key:22s} {o['n']:6d}  " + "  ".join(f"{x:>28s}" for x in cells))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(args.out, json.dumps(doc, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
