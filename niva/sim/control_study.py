"""The controllability study's model-side work (``niva control-study``; statistics in ``control_stats``).

- :func:`collect_agents`: for every vehicle and cyclist of a split that is simulated (valid at the current step)
  and has at least ``min_future_steps`` logged future steps, the recognition model's ``q(b)`` and the E-step's
  ``q(z)`` from its logged trajectory (``niva.sim.control.infer_factors``), what the log says (mean speed, the
  future end point in the agent's frame at the current step, the logged manoeuvre by the lane-graph classifier,
  the manoeuvres feasible from its lane) and, where the synthetic latents sidecar has it, the true style and
  intention: an :class:`AgentTable`.
- Two policies on top of :class:`~niva.sim.niva_policy.NivaPolicy` (the harness's NIVA, same sampling defaults):
  :class:`ForcedIntentionPolicy` fixes ``z`` of chosen agents and samples everything else as usual;
  :class:`StyleSweepPolicy` replays every agent with its inferred factors (``z = argmax q(z)``, ``b = E q(b)``,
  it reads the log: an oracle) and sets the chosen agents' style component along a direction to ``s``.
- :func:`simulate`: the harness loop (``niva.sim.runner.simulate_batch``) over a list of scenarios.
- :func:`classify_rollouts` / :func:`sweep_measures`: the manoeuvre of each rollout of chosen agents, and their
  free-flow speed and time headway.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

import numpy as np
import torch

from niva.data.features import collate, nearest_leader, scene_features
from niva.data.lane_graph import (
    LABELLED_TYPES,
    MANOEUVRES,
    LaneGraph,
    end_speed,
    labelled_tracks,
    logged_manoeuvre,
    wrap_angle,
)
from niva.data.scenario import CURRENT_TIME_INDEX, AgentType, ScenarioArrays
from niva.sim.batch import build_batch, scenario_seed, signal_schedule
from niva.sim.niva_policy import NivaPolicy
from niva.sim.rollouts import Rollouts
from niva.sim.sampler import Controls

STUDY_TYPES = {t: AgentType(t).name.lower() for t in LABELLED_TYPES}  # vehicle, cyclist
DT = 0.1
FREE_GAP = 30.0  # m: a step with no leader this close (bumper gap) is free flow
HEADWAY_MIN_SPEED = 2.0  # m/s: time headway gap / speed only where the agent moves at least this fast
HORIZON = 8.0  # s of the rollouts (feasibility reach)


# ================================================================================================ the agents


@dataclasses.dataclass
class AgentTable:
    """One row per studied agent (see :func:`collect_agents`); every field a numpy array of length n."""

    scenario_id: np.ndarray  # str
    track_index: np.ndarray  # int64: index into the scenario's tracks
    object_id: np.ndarray  # int64
    agent_type: np.ndarray  # int64 (1 vehicle, 3 cyclist)
    style_mean: np.ndarray  # float32 [n, Sb]: E q(b)
    intention_probs: np.ndarray  # float32 [n, K]: q(z)
    mean_speed: np.ndarray  # float64: mean logged speed over all valid steps (history + future)
    future_speed: np.ndarray  # float64: mean logged speed over the future steps
    speed_now: np.ndarray  # float64: logged speed at the current step
    end_local: np.ndarray  # float64 [n, 2]: last valid future position in the agent's frame at the current step
    log_label: np.ndarray  # str: the lane-graph classifier on the logged future
    feasible: np.ndarray  # bool [n, len(MANOEUVRES)]
    true_style: np.ndarray  # float64 (NaN: unknown)
    true_intention: np.ndarray  # str ("" unknown)
    log_summary: np.ndarray  # float64 [n, len(SUMMARY_FEATURES)]: the logged trajectory in a few numbers

    def __len__(self) -> int:
        return len(self.scenario_id)

    @property
    def intention(self) -> np.ndarray:
        """argmax q(z) per agent."""
        return self.intention_probs.argmax(1) if len(self) else np.zeros(0, np.int64)

    def subset(self, rows) -> AgentTable:
        return AgentTable(**{f.name: getattr(self, f.name)[rows] for f in dataclasses.fields(self)})

    def keys(self) -> list[tuple[str, int]]:
        return [(str(s), int(t)) for s, t in zip(self.scenario_id, self.track_index)]

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    @classmethod
    def from_arrays(cls, d) -> AgentTable:
        out = {}
        for f in dataclasses.fields(cls):
            v = np.asarray(d[f.name])
            out[f.name] = v.astype(str) if v.dtype.kind in "UO" else v
        return cls(**out)

    @classmethod
    def empty(cls, style_dim: int, k: int) -> AgentTable:
        z = np.zeros(0)
        return cls(np.zeros(0, str), z.astype(np.int64), z.astype(np.int64), z.astype(np.int64),
                   np.zeros((0, style_dim), np.float32), np.zeros((0, k), np.float32), z, z, z,
                   np.zeros((0, 2)), np.zeros(0, str), np.zeros((0, len(MANOEUVRES)), bool), z, np.zeros(0, str),
                   np.zeros((0, len(SUMMARY_FEATURES))))


def load_truth(latents_file: str | Path | None) -> dict[tuple[str, int], tuple[float, str]]:
    """(scenario_id, object_id) -> (true style, true intention) from a synthetic ``latents/<split>.parquet``."""
    if latents_file is None or not Path(latents_file).is_file():
        return {}
    import pandas as pd

    df = pd.read_parquet(latents_file, columns=["scenario_id", "object_id", "style", "intention"])
    return {(str(s), int(o)): (float(v), str(i)) for s, o, v, i in
            zip(df.scenario_id, df.object_id, df["style"], df["intention"])}


def feature_config(cfg, arr: ScenarioArrays):
    """The model config with room for every sim agent (as the policy builds its features)."""
    return cfg.replace(max_agents=max(cfg.max_agents, int(arr.is_sim_agent.sum())))


def _mean_speed(x, y, valid) -> float:
    idx = np.flatnonzero(valid)
    if len(idx) < 2:
        return float("nan")
    ok = np.diff(idx) == 1
    if not ok.any():
        return float("nan")
    d = np.hypot(np.diff(x[idx]), np.diff(y[idx]))[ok]
    return float(d.mean() / DT)


# What the supervised style reference reads of a logged trajectory (``trajectory_summary``): speed, the extremes of
# acceleration and braking, turning, standing, and the distance kept to the nearest other agent.
SUMMARY_FEATURES = ("mean_speed", "p90_speed", "max_speed", "p95_accel", "p5_accel", "mean_abs_accel",
                    "max_abs_yaw_rate", "stopped_fraction", "p10_nearest_m", "median_nearest_m")


def trajectory_summary(arr: ScenarioArrays, track: int) -> list[float]:
    """``SUMMARY_FEATURES`` of track ``track``'s whole logged trajectory (valid steps; derivatives from the logged
    velocities and headings, so a gap in the track does not fake an acceleration)."""
    tr = arr.tracks
    v = tr.valid[track]
    speed = np.hypot(tr.vx[track], tr.vy[track])[v]
    steps = np.flatnonzero(v)
    next_ok = np.diff(steps) == 1
    accel = (np.diff(speed) / DT)[next_ok] if len(speed) > 1 else np.zeros(0)
    yaw = (np.diff(np.unwrap(tr.heading[track][v])) / DT)[next_ok] if len(speed) > 1 else np.zeros(0)
    others = np.ones(tr.num_tracks, bool)
    others[track] = False
    dist = np.hypot(tr.x[others][:, v] - tr.x[track, v], tr.y[others][:, v] - tr.y[track, v])
    dist = np.where(tr.valid[others][:, v], dist, np.inf)
    nearest = dist.min(0) if len(dist) else np.full(len(speed), np.inf)
    nearest = np.where(np.isfinite(nearest), nearest, 100.0)  # nobody else: "far"

    def pct(x, q):
        return float(np.percentile(x, q)) if len(x) else 0.0

    return [float(speed.mean()), pct(speed, 90), float(speed.max()), pct(accel, 95), pct(accel, 5),
            float(np.abs(accel).mean()) if len(accel) else 0.0, float(np.abs(yaw).max()) if len(yaw) else 0.0,
            float((speed < 0.5).mean()), pct(nearest, 10), pct(nearest, 50)]


@dataclasses.dataclass(frozen=True)
class LoggedFuture:
    """Where a track's logged future ends, seen from its pose at the current step (``logged_future``)."""

    end_step: int  # the last valid future step
    end_local: tuple[float, float]  # (along, across) m of the end position in the agent's frame at "now"
    heading_change: float  # rad, wrapped to [-pi, pi)
    label: str  # the lane-graph classifier on the logged future


def logged_future(arr: ScenarioArrays, graph: LaneGraph, track: int) -> LoggedFuture:
    """The :class:`LoggedFuture` of ``track`` (valid now, with at least one valid future step): its end point in
    its frame at the current step and the lane-graph label of how it got there (``logged_manoeuvre``)."""
    tr, now = arr.tracks, arr.current_time_index
    v = tr.valid[track]
    e = int((np.flatnonzero(v[now + 1:]) + now + 1)[-1])
    x0, y0, h0 = float(tr.x[track, now]), float(tr.y[track, now]), float(tr.heading[track, now])
    dx, dy = float(tr.x[track, e]) - x0, float(tr.y[track, e]) - y0
    c, s = np.cos(h0), np.sin(h0)
    turn = float(wrap_angle(float(tr.heading[track, e]) - h0))
    return LoggedFuture(e, (c * dx + s * dy, -s * dx + c * dy), turn, logged_manoeuvre(arr, graph, track))


def study_rows(arr: ScenarioArrays, min_future_steps: int) -> np.ndarray:
    """Track indices of the studied agents of a scenario: the sim agents among the tracks whose logged future the
    lane graph can read (``lane_graph.labelled_tracks``: vehicles and cyclists valid at the current step with at
    least ``min_future_steps`` valid logged future steps)."""
    rows = labelled_tracks(arr, min_future_steps)
    return rows[arr.is_sim_agent[rows]]


@torch.no_grad()
def collect_agents(model, scenarios: Iterable[ScenarioArrays], *, truth: dict | None = None,
                   min_future_steps: int = 40, batch_size: int = 8, max_scenarios: int | None = None,
                   progress=None) -> AgentTable:
    """The :class:`AgentTable` of ``scenarios`` (see the module docstring). ``progress``: a tqdm bar (updated per
    scenario) or None."""
    from niva.sim.control import infer_factors

    truth = truth or {}
    cfg = model.cfg
    device = next(model.parameters()).device
    cols: dict[str, list] = {f.name: [] for f in dataclasses.fields(AgentTable)}
    chunk: list[ScenarioArrays] = []

    def flush():
        if not chunk:
            return
        feat_cfg = cfg.replace(max_agents=max(feature_config(cfg, a).max_agents for a in chunk))
        scenes = [scene_features(a, feat_cfg) for a in chunk]
        q = infer_factors(model, collate(scenes).to(device))
        mean = q.style_mean.float().cpu().numpy()
        probs = q.intention_probs.float().cpu().numpy()
        for b, (arr, scene) in enumerate(zip(chunk, scenes)):
            row_of = {int(t): j for j, t in enumerate(scene.track_index)}
            graph = LaneGraph(arr.map)
            tr = arr.tracks
            now = arr.current_time_index
            for t in study_rows(arr, min_future_steps):
                j = row_of.get(int(t))
                if j is None:
                    continue
                v = tr.valid[t]
                fut = logged_future(arr, graph, int(t))
                x0, y0, h0 = float(tr.x[t, now]), float(tr.y[t, now]), float(tr.heading[t, now])
                speed_now = float(np.hypot(tr.vx[t, now], tr.vy[t, now]))
                feas = graph.feasible((x0, y0, h0), speed_now, HORIZON)
                key = (arr.scenario_id, int(tr.object_id[t]))
                style, intention = truth.get(key, (float("nan"), ""))
                cols["scenario_id"].append(arr.scenario_id)
                cols["track_index"].append(int(t))
                cols["object_id"].append(int(tr.object_id[t]))
                cols["agent_type"].append(int(tr.object_type[t]))
                cols["style_mean"].append(mean[b, j])
                cols["intention_probs"].append(probs[b, j])
                cols["mean_speed"].append(_mean_speed(tr.x[t], tr.y[t], v))
                fv = v.copy()
                fv[:now] = False
                cols["future_speed"].append(_mean_speed(tr.x[t], tr.y[t], fv))
                cols["speed_now"].append(speed_now)
                cols["end_local"].append(fut.end_local)
                cols["log_label"].append(fut.label)
                cols["feasible"].append([m in feas for m in MANOEUVRES])
                cols["true_style"].append(style)
                cols["true_intention"].append(intention)
                cols["log_summary"].append(trajectory_summary(arr, int(t)))
        if progress is not None:
            progress.update(len(chunk))
        chunk.clear()

    for k, arr in enumerate(scenarios):
        if max_scenarios is not None and k >= max_scenarios:
            break
        chunk.append(arr)
        if len(chunk) >= batch_size:
            flush()
    flush()
    if not cols["scenario_id"]:
        return AgentTable.empty(cfg.style_dim, cfg.num_intentions)
    return AgentTable(
        scenario_id=np.asarray(cols["scenario_id"], str), track_index=np.asarray(cols["track_index"], np.int64),
        object_id=np.asarray(cols["object_id"], np.int64), agent_type=np.asarray(cols["agent_type"], np.int64),
        style_mean=np.stack(cols["style_mean"]).astype(np.float32),
        intention_probs=np.stack(cols["intention_probs"]).astype(np.float32),
        mean_speed=np.asarray(cols["mean_speed"], np.float64),
        future_speed=np.asarray(cols["future_speed"], np.float64),
        speed_now=np.asarray(cols["speed_now"], np.float64), end_local=np.asarray(cols["end_local"], np.float64),
        log_label=np.asarray(cols["log_label"], str), feasible=np.asarray(cols["feasible"], bool),
        true_style=np.asarray(cols["true_style"], np.float64), true_intention=np.asarray(cols["true_intention"], str),
        log_summary=np.asarray(cols["log_summary"], np.float64),
    )


# ================================================================================================ policies


ControlsFn = Callable[[object, object], Controls | None]


class ForcedIntentionPolicy(NivaPolicy):
    """NIVA with ``z`` fixed for the agents in ``forced`` {(scenario_id, track_index): k}; every other draw (the
    other agents' intentions, all styles and noise) as the unconditioned policy makes it for the same seed."""

    name = "niva-forced-intention"

    def __init__(self, forced: dict[tuple[str, int], int], **kwargs):
        super().__init__(**kwargs)
        self.forced = dict(forced)

    def _latent_controls(self, nb) -> Controls | None:
        B, N = nb.agent_mask.shape
        z = torch.full((B, N), -1, dtype=torch.long)
        tracks = nb.track_index.cpu().numpy()
        mask = nb.agent_mask.cpu().numpy()
        for b in range(B):
            sid = nb.scenario_id[b]
            for j in range(N):
                k = self.forced.get((sid, int(tracks[b, j]))) if mask[b, j] else None
                if k is not None:
                    z[b, j] = int(k)
        return Controls(intention=z.to(self.device))


class StyleSweepPolicy(NivaPolicy):
    """Every agent replayed with its inferred factors (it reads the logged future: an oracle); the agents in
    ``chosen`` {(scenario_id, track_index)} get their style component along the unit vector ``direction`` set to
    ``s`` (the rest of the driver kept: ``b + (s - b.u) u``)."""

    name = "niva-style-sweep"
    uses_logged_future = True

    def __init__(self, chosen: Iterable[tuple[str, int]], direction: Sequence[float], s: float, **kwargs):
        super().__init__(**kwargs)
        self.chosen = set(chosen)
        self.u = torch.as_tensor(np.asarray(direction, np.float32))
        self.s = float(s)

    def _latent_controls(self, nb) -> Controls:
        from niva.sim.control import infer_factors

        q = infer_factors(self.model, nb)
        z, b = q.intention.clone(), q.style_mean.clone()
        u = self.u.to(b.device, b.dtype)
        tracks = nb.track_index.cpu().numpy()
        mask = nb.agent_mask.cpu().numpy()
        for i in range(b.shape[0]):
            for j in range(b.shape[1]):
                if mask[i, j] and (nb.scenario_id[i], int(tracks[i, j])) in self.chosen:
                    b[i, j] = b[i, j] + (self.s - (b[i, j] * u).sum()) * u
        return Controls(intention=z, style=b)


def simulate(policy, scenarios: Sequence[ScenarioArrays], num_rollouts: int, seed: int = 0, batch_size: int = 8,
             progress=None) -> list[Rollouts]:
    """The harness's closed loop (``niva.sim.runner.simulate_batch``: logged signal states handed over step by
    step, seeds ``scenario_seed(seed, scenario_id)``) for ``scenarios``, in input order."""
    from niva.sim.runner import simulate_batch

    out: list[Rollouts] = []
    for i in range(0, len(scenarios), batch_size):
        part = list(scenarios[i:i + batch_size])
        batch = build_batch(part, [scenario_seed(seed, a.scenario_id) for a in part],
                            include_future=policy.uses_logged_future)
        out.extend(simulate_batch(policy, batch, num_rollouts, signal_schedule(part)))
        if progress is not None:
            progress.update(len(part))
    return out


# ================================================================================================ rollouts


def _columns(arr: ScenarioArrays, rollouts: Rollouts, tracks: Sequence[int]) -> list[int]:
    pos = {int(o): i for i, o in enumerate(rollouts.object_id)}
    ids = arr.tracks.object_id
    return [pos[int(ids[t])] for t in tracks]


def classify_rollouts(arr: ScenarioArrays, rollouts: Rollouts, tracks: Sequence[int],
                      graph: LaneGraph | None = None) -> np.ndarray:
    """str [len(tracks), R]: the lane-graph manoeuvre of each rollout of each agent (track index) from its logged
    pose at the current step to its simulated pose at the last step (queue test against the other agents)."""
    graph = graph or LaneGraph(arr.map)
    tr = arr.tracks
    now = arr.current_time_index
    cols = _columns(arr, rollouts, tracks)
    traj = rollouts.trajectory
    R = traj.shape[0]
    out = np.empty((len(tracks), R), dtype=object)
    for i, (t, n) in enumerate(zip(tracks, cols)):
        start = (tr.x[t, now], tr.y[t, now], tr.heading[t, now])
        for r in range(R):
            path = traj[r, n]
            others = np.delete(traj[r, :, -1, :2], n, axis=0)
            out[i, r] = graph.classify(start, path[-1, [0, 1, 3]], end_speed(path[:, :2]), others)
    return out.astype(str)


def sweep_measures(arr: ScenarioArrays, rollouts: Rollouts, tracks: Sequence[int]) -> dict[str, np.ndarray]:
    """Per agent (track index) and rollout [len(tracks), R]: ``free_speed`` (the 90th percentile of speed over the
    steps with no leader within ``FREE_GAP`` m; NaN with under 10 such steps), ``headway`` (the median of bumper
    gap / speed over the steps with a leader within ``niva.data.features.LEADER_RANGE`` m while moving at least
    ``HEADWAY_MIN_SPEED``; NaN with under 5 such steps) and ``mean_speed`` (all steps)."""
    tr = arr.tracks
    cols = _columns(arr, rollouts, tracks)
    traj = torch.as_tensor(rollouts.trajectory)  # [R, N, T, 4]
    R, N, T, _ = traj.shape
    sim_tracks = np.flatnonzero(arr.is_sim_agent)
    size = np.stack([tr.length[sim_tracks, CURRENT_TIME_INDEX], tr.width[sim_tracks, CURRENT_TIME_INDEX],
                     tr.height[sim_tracks, CURRENT_TIME_INDEX]], -1).astype(np.float32)
    order = {int(o): i for i, o in enumerate(tr.object_id[sim_tracks])}
    size = size[[order[int(o)] for o in rollouts.object_id]]
    has, gap, _ = nearest_leader(traj, torch.ones(R, N, T, dtype=torch.bool),
                                 torch.as_tensor(size)[None].expand(R, N, 3))
    has, gap = has.numpy().transpose(0, 2, 1), gap.numpy().transpose(0, 2, 1)  # [R, N, T]
    xy = rollouts.trajectory[..., :2].astype(np.float64)
    speed = np.hypot(*np.diff(xy, axis=2).transpose(3, 0, 1, 2)) / DT  # [R, N, T-1]
    free = ~(has & (gap < FREE_GAP))[:, :, 1:]
    follow = (has & (gap > 0))[:, :, 1:] & (speed >= HEADWAY_MIN_SPEED)
    out = {k: np.full((len(tracks), R), np.nan) for k in ("free_speed", "headway", "mean_speed")}
    for i, n in enumerate(cols):
        for r in range(R):
            v = speed[r, n]
            out["mean_speed"][i, r] = v.mean()
            if free[r, n].sum() >= 10:
                out["free_speed"][i, r] = np.percentile(v[free[r, n]], 90)
            if follow[r, n].sum() >= 5:
                out["headway"][i, r] = np.median(gap[r, n, 1:][follow[r, n]] / v[follow[r, n]])
    return out
