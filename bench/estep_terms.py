"""Which term of the intention E-step reads the manoeuvre? (the reading behind ``estep_likelihood_weight``)

    python bench/estep_terms.py --checkpoint CKPT [--data data/synth] [--json OUT.json]

For the validation split's studied agents (vehicles and cyclists valid now with >= 40 logged future steps, sim
agents, with a true intention), the argmax over intentions of each term the E-step can add - the open-loop
log-likelihood of the logged steps, the goal density of the end pose (models with a goal head), the conditional
prior - and of their sums, each scored against the true intention (NMI, accuracy of code k = manoeuvre k) and
against the lane-graph label of the logged future (accuracy where there is one). Code k = manoeuvre k only holds
for models trained with ``intention_labels: lane_graph``; the NMI holds for any. Nothing here is a training run:
seconds on the 64 validation scenarios.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np
import torch

from niva.data.features import collate, scene_features
from niva.data.lane_graph import MANOEUVRES, manoeuvre_labels
from niva.model.checkpoint import load_checkpoint
from niva.sim.control import training_scenarios
from niva.sim.control_stats import nmi
from niva.sim.control_study import load_truth, study_rows

MIN_FUTURE_STEPS = 40  # as the controllability study


@torch.no_grad()
def term_scores(model, scenarios, truth: dict, batch_size: int = 8):
    """``(terms {name: [A, K]}, true intention [A], label index [A] (-1 none), future steps [A])``."""
    cfg = model.cfg
    terms: dict[str, list] = {"likelihood": [], "goal": [], "prior": []}
    true, label, steps = [], [], []
    arrs = list(scenarios)
    for i in range(0, len(arrs), batch_size):
        chunk = arrs[i:i + batch_size]
        scenes = [scene_features(a, cfg) for a in chunk]
        batch = collate(scenes)
        ll, _ = model.intention_log_likelihood(batch)
        log_p = model.intention_log_prior(batch)
        goal = model.goal_log_likelihood(batch)[0] if model.goal_head is not None else torch.zeros_like(ll)
        for b, (arr, scene) in enumerate(zip(chunk, scenes)):
            labels = manoeuvre_labels(arr, scene.track_index)
            studied = set(study_rows(arr, MIN_FUTURE_STEPS).tolist())
            for j, t in enumerate(scene.track_index.tolist()):
                key = (arr.scenario_id, int(arr.tracks.object_id[t]))
                if t not in studied or key not in truth:
                    continue
                true.append(truth[key][1])
                label.append(int(labels[j]))
                steps.append(int(arr.tracks.valid[t, arr.current_time_index + 1:].sum()))
                for name, x in (("likelihood", ll), ("goal", goal), ("prior", log_p)):
                    terms[name].append(x[b, j].float().numpy())
    return {k: np.stack(v) for k, v in terms.items()}, np.array(true), np.array(label), np.array(steps)


def readings(terms, true, label, steps) -> dict[str, dict]:
    """Per term and sum: NMI against the truth, accuracy of code k = manoeuvre k against the truth and the label."""
    per_step = terms["likelihood"] / np.maximum(steps, 1)[:, None]
    combos = {"likelihood": terms["likelihood"], "goal": terms["goal"], "prior": terms["prior"],
              "goal + prior": terms["goal"] + terms["prior"],
              "likelihood / steps + goal + prior": per_step + terms["goal"] + terms["prior"],
              "likelihood + goal + prior": terms["likelihood"] + terms["goal"] + terms["prior"]}
    out = {}
    labelled = label >= 0
    for name, score in combos.items():
        k = score.argmax(1)
        named = np.array([MANOEUVRES[i] if i < len(MANOEUVRES) else "" for i in k])
        out[name] = {"nmi_truth": nmi(k.tolist(), true.tolist()), "accuracy_truth": float(np.mean(named == true)),
                     "accuracy_label": float(np.mean(k[labelled] == label[labelled])) if labelled.any() else None,
                     "codes": np.bincount(k, minlength=score.shape[1]).tolist()}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--data", default="data/synth")
    ap.add_argument("--json", default=None, help="also write the readings here")
    args = ap.parse_args(argv)
    torch.set_num_threads(2)
    model, _ = load_checkpoint(args.checkpoint)
    truth = load_truth(f"{args.data}/latents/validation.parquet")
    terms, true, label, steps = term_scores(model, training_scenarios(args.data, "validation"), truth)
    res = readings(terms, true, label, steps)
    print(f"{len(true)} agents, {int((label >= 0).sum())} with a lane-graph label")
    for name, r in res.items():
        acc_label = "-" if r["accuracy_label"] is None else f"{r['accuracy_label']:.3f}"
        print(f"{name:36s} NMI {r['nmi_truth']:.3f}  accuracy (truth) {r['accuracy_truth']:.3f}  "
              f"accuracy (label) {acc_label}  codes {r['codes']}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"checkpoint": args.checkpoint, "agents": len(true), "readings": res}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
