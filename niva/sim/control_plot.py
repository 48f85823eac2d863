"""``niva plot --control``: one agent's rollouts over a grid of intentions (columns) x aggressiveness (rows).

Like the paper's qualitative figure: with the same history, a different ``z`` should lead to another manoeuvre
and a larger ``s`` (style along the learned aggressiveness direction, see ``niva.sim.control``) to a faster,
more aggressive one. Every other agent keeps the factors inferred from its observed trajectory (``q(b)`` mean,
``argmax q(z)``) when the scenario has a logged future ("same drivers"), and every cell uses the same seed, so
the only thing that changes between cells is the chosen agent's one factor. All cells are simulated as one batch
(the scene repeated once per cell). Each cell's title gives the chosen agent's mean simulated speed.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
import torch


def _pick_agent(arr, requested: int | None) -> int:
    tr = arr.tracks
    if requested is not None:
        hits = np.flatnonzero(tr.object_id == requested)
        if len(hits) == 0 or not arr.is_sim_agent[hits[0]]:
            raise ValueError(f"scenario {arr.scenario_id}: object {requested} is not a sim agent")
        return int(hits[0])
    cand = np.flatnonzero(arr.is_sim_agent & arr.is_eval_agent & (tr.object_type == 1))
    if len(cand) == 0:
        cand = np.flatnonzero(arr.is_sim_agent)
    xy = np.stack([tr.x, tr.y], -1)
    seg = np.linalg.norm(np.diff(xy, axis=1), axis=-1) * (tr.valid[:, 1:] & tr.valid[:, :-1])
    return int(cand[np.argmax(seg[cand].sum(1))])


def control_grid(model, arr, *, agent_track: int, styles, direction, num_rollouts: int = 8, seed: int = 0):
    """Simulate the grid. Returns (poses [S, K, R, N, T, 4] model frame, model row of the agent, scene features)."""
    from niva.data.features import collate, scene_features
    from niva.sim.control import infer_factors
    from niva.sim.sampler import ClosedLoopSampler, Controls, SamplerOptions

    cfg = model.cfg
    feat_cfg = cfg.replace(max_agents=max(cfg.max_agents, int(arr.is_sim_agent.sum())))
    scene = scene_features(arr, feat_cfg)
    rows = np.flatnonzero(scene.track_index == agent_track)
    if len(rows) == 0:
        raise ValueError(f"scenario {arr.scenario_id}: track {agent_track} is not in the model features")
    j = int(rows[0])
    K = cfg.num_intentions
    S = len(styles)
    device = next(model.parameters()).device
    one = collate([scene]).to(device)
    if scene.pose.shape[1] > cfg.num_history + 1:  # observed future: every agent keeps its inferred factors
        q = infer_factors(model, one)
        base_z, base_b = q.intention[0], q.style_mean[0]
    else:
        base_z = torch.full((one.agent_mask.shape[1],), -1, dtype=torch.long, device=device)
        base_b = None
    batch = collate([scene] * (S * K)).to(device)
    N = batch.agent_mask.shape[1]
    z = base_z[None].repeat(S * K, 1)
    b = torch.zeros(S * K, N, cfg.style_dim, device=device) if base_b is None else base_b[None].repeat(S * K, 1, 1)
    mask = torch.zeros(S * K, N, dtype=torch.bool, device=device) if base_b is None else one.agent_mask.repeat(S * K, 1)
    for si, s in enumerate(styles):
        for k in range(K):
            c = si * K + k
            z[c, j] = k
            b[c, j] = direction.set_aggressiveness(b[c, j], float(s))
            mask[c, j] = True
    sampler = ClosedLoopSampler(model, SamplerOptions(num_rollouts=num_rollouts))
    res = sampler.sample(batch, [seed] * (S * K), controls=Controls(intention=z, style=b, style_mask=mask))
    poses = res.pose.cpu().numpy().reshape(S, K, num_rollouts, N, -1, 4)
    return poses, j, scene


def plot_control_grid(arr, poses: np.ndarray, j: int, scene, styles, out_path: str | os.PathLike,
                      direction=None) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from niva.atomic import atomic_write_with
    from niva.data.scenario import MapType

    S, K, R, N, T, _ = poses.shape
    origin = scene.origin
    hist = scene.pose[:, : scene.current_index + 1]
    hist_valid = scene.valid[:, : scene.current_index + 1]
    fut = scene.pose[j, scene.current_index + 1:]
    fut_valid = scene.valid[j, scene.current_index + 1:]
    target = poses[:, :, :, j, :, :2]
    pts = np.concatenate([target.reshape(-1, 2), hist[j][hist_valid[j]][:, :2]])
    lo, hi = pts.min(0), pts.max(0)
    half = max(float((hi - lo).max()) / 2 + 8.0, 20.0)
    centre = (lo + hi) / 2
    m = arr.map
    fig, axes = plt.subplots(S, K, figsize=(2.6 * K, 2.6 * S + 0.6), squeeze=False)
    colors = plt.cm.tab10(np.arange(K) % 10)
    for si in range(S):
        for k in range(K):
            ax = axes[si, k]
            for f in range(m.num_features):
                t = MapType(int(m.feature_type[f]))
                if t not in (MapType.LANE, MapType.ROAD_EDGE):
                    continue
                p = m.polyline(f)[:, :2].astype(np.float64) - origin[:2]
                ax.plot(p[:, 0], p[:, 1], color="#c8c8c8" if t == MapType.LANE else "#404040",
                        lw=0.4 if t == MapType.LANE else 0.8, zorder=1)
            for n in range(N):
                if n == j or not scene.valid[n, scene.current_index]:
                    continue
                for r in range(R):
                    ax.plot(poses[si, k, r, n, :, 0], poses[si, k, r, n, :, 1], color="#9a9a9a", lw=0.3, alpha=0.4,
                            zorder=2)
                ax.plot(*hist[n, hist_valid[n], :2].T, color="#606060", lw=0.8, zorder=3)
            if fut_valid.any():
                ax.plot(*fut[fut_valid, :2].T, color="black", lw=0.8, ls="--", zorder=4)
            for r in range(R):
                ax.plot(target[si, k, r, :, 0], target[si, k, r, :, 1], color=colors[k], lw=0.9, alpha=0.8, zorder=5)
            ax.plot(*hist[j, hist_valid[j], :2].T, color="black", lw=1.6, zorder=6)
            step = np.linalg.norm(np.diff(target[si, k], axis=1), axis=-1) / 0.1
            ax.set_title(f"z={k}  s={styles[si]:+g}\nmean {step.mean():.1f} m/s", fontsize=7)
            ax.set_xlim(centre[0] - half, centre[0] + half)
            ax.set_ylim(centre[1] - half, centre[1] + half)
            ax.set_aspect("equal")
            ax.set_xticks([])
            ax.set_yticks([])
    oid = int(arr.tracks.object_id[scene.track_index[j]])
    extra = ""
    if direction is not None and direction.corr_speed_heldout == direction.corr_speed_heldout:
        extra = f"; direction: corr(s, speed) held-out {direction.corr_speed_heldout:.2f}"
        if direction.corr_true_style is not None:
            extra += f", corr(s, true style) {direction.corr_true_style:.2f}"
    fig.suptitle(f"scenario {arr.scenario_id}, agent {oid}: intention z (columns) x aggressiveness s (rows), "
                 f"{R} rollouts each{extra}\nblack: history, dashed: logged future, grey: other agents", fontsize=8)
    fig.tight_layout()
    out_path = Path(out_path)
    atomic_write_with(out_path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    plt.close(fig)
    return out_path


def control_plots(data, out: str | os.PathLike, styles: Sequence[float], *,
                  checkpoint: str | os.PathLike | None = None, scenarios: Sequence[str] | None = None,
                  agent: int | None = None, num_rollouts: int = 8, seed: int = 0,
                  style_data: str | os.PathLike = "data/synth") -> Iterator[Path]:
    """``niva plot --control``: the grid PNG ``out/<scenario_id>_control.png`` of each scenario of ``scenarios``
    (default: the first of ``data``), yielded as each is written; ``checkpoint`` None: the default one, whose
    aggressiveness direction is fitted on ``style_data``'s training split when none is saved beside it."""
    from niva.data.scenario import scenario_from_proto
    from niva.data.womd import read_scenarios
    from niva.model.checkpoint import load_checkpoint
    from niva.model.provenance import default_checkpoint
    from niva.sim.control import ensure_style_direction

    checkpoint = Path(checkpoint) if checkpoint else default_checkpoint()
    model, _ = load_checkpoint(checkpoint)
    styles = list(styles)
    direction = ensure_style_direction(model, checkpoint, data=style_data)
    wanted = set(scenarios or [])
    arrays = []
    for proto in read_scenarios(data):
        if (not wanted and not arrays) or proto.scenario_id in wanted:
            arrays.append(scenario_from_proto(proto))
        if (not wanted and arrays) or (wanted and len(arrays) == len(wanted)):
            break
    if not arrays:
        raise ValueError(f"no scenario {sorted(wanted)} in {data}" if wanted else f"no scenario in {data}")
    for arr in arrays:
        track = _pick_agent(arr, agent)
        poses, j, scene = control_grid(model, arr, agent_track=track, styles=styles, direction=direction,
                                       num_rollouts=num_rollouts, seed=seed)
        yield plot_control_grid(arr, poses, j, scene, styles, Path(out) / f"{arr.scenario_id}_control.png", direction)
