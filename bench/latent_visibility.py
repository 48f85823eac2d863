"""How much of the synthetic world's true intention and style does a logged scenario reveal at all?

    python bench/latent_visibility.py [--data data/synth] [--train 400] [--val 64] [--json OUT.json]
                                      [--checkpoint CKPT [--margin-scenes 8]]

The controllability study judges NIVA's latents against the truth (targets: intention NMI >= 0.6, style Spearman
>= 0.8). This script asks what any model could reach, by fitting models *told the answer* on the training split
and scoring them on the validation split's studied agents (vehicles and cyclists valid now with >= 40 logged
future steps, as the study):

- intention: NMI against the true intention of a k-means (K = 6) of the logged end point in several encodings
  (unsupervised), of the lane-graph label of the logged future (the study's reference) and of a decision tree
  fitted to the true intention on the end point, heading change, the distance constant velocity would cover and
  the lane-graph label (supervised);
- style: Spearman against the true style of single log summaries and of the study's supervised reference
  (gradient-boosted trees on ``niva.sim.control_study.SUMMARY_FEATURES``).

Nothing here is a NIVA figure; it bounds what the study's targets can mean on this data. With ``--checkpoint``
it also prints how strongly that model's E-step separates the intentions: per agent of the first
``--margin-scenes`` validation scenes, the open-loop log-likelihood of the logged future under the best intention
minus the second best and minus the worst (the goal lever needs a weight that makes its goal density count
against these margins).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

K = 6
MIN_FUTURE = 40


def agents(data: str, split: str, limit: int) -> dict[str, np.ndarray]:
    """Per studied agent: the end point in its frame at "now", heading change, constant-velocity reach, the
    lane-graph label, the log summary and the truth."""
    from niva.data.lane_graph import LaneGraph
    from niva.jobs.control_study import _iter_split
    from niva.sim.control_study import load_truth, logged_future, study_rows, trajectory_summary

    truth = load_truth(Path(data) / "latents" / f"{split}.parquet")
    rows: dict[str, list] = {k: [] for k in ("lon", "lat", "dyaw", "cv", "label", "summary", "style", "intention")}
    for arr in _iter_split(data, split, False, False, limit):
        tr, now = arr.tracks, arr.current_time_index
        graph = LaneGraph(arr.map)
        for t in study_rows(arr, MIN_FUTURE):
            key = (arr.scenario_id, int(tr.object_id[t]))
            if key not in truth:
                continue
            fut = logged_future(arr, graph, int(t))
            rows["label"].append(fut.label)
            rows["lon"].append(fut.end_local[0])
            rows["lat"].append(fut.end_local[1])
            rows["dyaw"].append(fut.heading_change)
            rows["cv"].append(float(np.hypot(tr.vx[t, now], tr.vy[t, now])) * (fut.end_step - now) * 0.1)
            rows["summary"].append(trajectory_summary(arr, int(t)))
            rows["style"].append(truth[key][0])
            rows["intention"].append(truth[key][1])
    return {k: np.asarray(v) for k, v in rows.items()}


def estep_margins(checkpoint: str, data: str, scenes: int) -> dict[str, list[float]]:
    """Quantiles (10/50/90 %) over agents of best-minus-second and best-minus-worst open-loop log-likelihood of
    the logged future over the intentions (nats; the E-step's scores without prior or goal)."""
    import torch

    from niva.data.features import collate, scene_features
    from niva.jobs.control_study import _iter_split
    from niva.model.checkpoint import load_checkpoint

    model, _ = load_checkpoint(checkpoint, "cpu")
    model.eval()
    arrays = list(_iter_split(data, "validation", False, False, scenes))
    second, worst = [], []
    with torch.no_grad():
        for i in range(0, len(arrays), 4):
            batch = collate([scene_features(a, model.cfg) for a in arrays[i:i + 4]])
            ll, seen = model.intention_log_likelihood(batch)
            top = ll.topk(2, dim=-1).values
            second.append((top[..., 0] - top[..., 1])[seen])
            worst.append((ll.max(-1).values - ll.min(-1).values)[seen])
    q = [10, 50, 90]
    return {"agents": int(torch.cat(second).numel()),
            "best_minus_second": np.percentile(torch.cat(second).numpy(), q).round(2).tolist(),
            "best_minus_worst": np.percentile(torch.cat(worst).numpy(), q).round(2).tolist()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="data/synth")
    ap.add_argument("--train", type=int, default=400, help="training scenarios the supervised models fit")
    ap.add_argument("--val", type=int, default=64, help="validation scenarios scored")
    ap.add_argument("--json", default=None, help="also write the figures here")
    ap.add_argument("--checkpoint", default=None, help="also print this model's E-step margins")
    ap.add_argument("--margin-scenes", type=int, default=8)
    args = ap.parse_args(argv)

    from sklearn.ensemble import HistGradientBoostingRegressor
    from sklearn.tree import DecisionTreeClassifier

    from niva.sim.control_stats import kmeans_labels, nmi, spearman
    from niva.sim.control_study import SUMMARY_FEATURES

    tr, va = agents(args.data, "training", args.train), agents(args.data, "validation", args.val)
    out: dict = {"n_train_agents": len(tr["style"]), "n_val_agents": len(va["style"]), "intention_nmi": {},
                 "style_spearman": {}}

    def standard(x):
        return (x - x.mean(0)) / np.where(x.std(0) > 0, x.std(0), 1.0)

    encodings = {"end point (along, across)": np.c_[va["lon"], va["lat"]],
                 "end point + heading change": np.c_[va["lon"], va["lat"], va["dyaw"]],
                 "along - constant-velocity reach, across, heading change": np.c_[va["lon"] - va["cv"], va["lat"],
                                                                                  va["dyaw"]]}
    for name, x in encodings.items():
        out["intention_nmi"][f"k-means (K={K}) of {name}"] = nmi(kmeans_labels(standard(x), K, 0), va["intention"])
    out["intention_nmi"]["lane-graph label of the logged future"] = nmi(va["label"], va["intention"])
    cats = sorted(set(tr["label"]) | set(va["label"]))

    def tree_x(d):
        onehot = np.stack([d["label"] == c for c in cats], 1).astype(float)
        return np.c_[d["lon"], d["lat"], d["dyaw"], d["cv"], onehot]

    for depth in (4, 8):
        tree = DecisionTreeClassifier(max_depth=depth, random_state=0).fit(tree_x(tr), tr["intention"])
        pred = tree.predict(tree_x(va))
        out["intention_nmi"][f"decision tree (depth {depth}) on end point + lane-graph label, supervised"] = \
            nmi(pred, va["intention"])
        out[f"intention_accuracy_tree_depth_{depth}"] = float((pred == va["intention"]).mean())

    for j, name in enumerate(SUMMARY_FEATURES):
        out["style_spearman"][f"{name} alone"] = spearman(va["summary"][:, j], va["style"])
    reg = HistGradientBoostingRegressor(max_iter=300, learning_rate=0.05, random_state=0)
    reg.fit(tr["summary"], tr["style"])
    out["style_spearman"]["boosted trees on all summaries, supervised (the study's reference)"] = \
        spearman(reg.predict(va["summary"]), va["style"])

    print(f"{out['n_train_agents']} training / {out['n_val_agents']} validation agents")
    for group in ("intention_nmi", "style_spearman"):
        print(f"\n{group}:")
        for name, value in out[group].items():
            print(f"  {value:+.3f}  {name}")
    if args.checkpoint:
        out["estep_margins"] = {"checkpoint": args.checkpoint, "scenes": args.margin_scenes,
                                **estep_margins(args.checkpoint, args.data, args.margin_scenes)}
        m = out["estep_margins"]
        print(f"\nE-step margins of {args.checkpoint} ({m['agents']} agents, 10/50/90 %): best - second "
              f"{m['best_minus_second']} nats, best - worst {m['best_minus_worst']} nats")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
