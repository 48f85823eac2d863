"""Scenario + rollouts protos -> the plain float32 arrays the fast engine computes on.

Why its own reader (and not ``niva.data.scenario``): the fast engine must see exactly what the official
``metric_features`` sees - proto doubles rounded to float32, the official padding of polylines (which decides the
cyclic wrap of road edges and the phantom "segment to the origin" of lanes), the official agent selection. This
module is the one place that encodes those proto-level conventions for the fast engine.

Sample axis A: index 0 is the logged future (log validity), 1..R are the rollouts (all future steps valid).
Object axis N: evaluated agents first (sorted ids, as ``get_evaluation_sim_agent_ids``), then the other sim agents.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from niva.data.scenario import CURRENT_TIME_INDEX
from niva.errors import NivaError

N_STEPS = 91
N_FUTURE = N_STEPS - CURRENT_TIME_INDEX - 1
_CYCLIC_TOLERANCE_M2 = 1.0
_STOP_STATES = (1, 4)  # LANE_STATE_ARROW_STOP, LANE_STATE_STOP
_SURFACE_STREET = 2  # map_pb2.LaneCenter.TYPE_SURFACE_STREET
BLOCK = 8  # segments per pruning block


class FastInputError(ValueError, NivaError):
    """A scenario or its rollouts cannot be scored (names the scenario and the offending field)."""


@dataclass
class RoadEdgeTable:
    """Road-edge segments in the official flat (polyline, segment) order with their neighbour relations."""

    start: np.ndarray  # float32 [S, 3]
    end: np.ndarray  # float32 [S, 3]
    prev: np.ndarray  # int64 [S]: neighbour used when the projection falls before the start, -1: none
    next: np.ndarray  # int64 [S]: neighbour used when the projection falls after the end, -1: none
    convex_before: np.ndarray  # bool [S]: cross(prev, this) > 0
    convex_after: np.ndarray  # bool [S]: cross(this, next) > 0
    blocks: np.ndarray  # int64 [NB, BLOCK]: segment indices per block, -1 padding


@dataclass
class LaneTable:
    """Surface-street lane segments as the official red-light code sees them (padding included)."""

    start: np.ndarray  # float32 [S, 2]
    end: np.ndarray  # float32 [S, 2]
    lane: np.ndarray  # int64 [S]: index into ``lane_ids``
    lane_ids: np.ndarray  # int64 [L]
    blocks: np.ndarray  # int64 [NB, BLOCK]


@dataclass
class SignalTable:
    """Per step and signalled lane: the stop-point 'fence' segment and whether it is an active red."""

    lane_id: np.ndarray  # int64 [K]
    active: np.ndarray  # bool [T, K]: state STOP/ARROW_STOP and the lane is a surface-street lane
    fence_start: np.ndarray  # float32 [T, K, 2]
    fence_dir: np.ndarray  # float32 [T, K, 2]: fence end - fence start
    stop_rel_t: np.ndarray  # float32 [T, K]


@dataclass
class PreparedScenario:
    scenario_id: str
    object_id: np.ndarray  # int64 [N]
    n_eval: int
    eval_type: np.ndarray  # int64 [E]
    xyzh: np.ndarray  # float32 [A, N, 91, 4]
    lwh: np.ndarray  # float32 [N, 91, 3]
    valid: np.ndarray  # bool [A, N, 91]
    road_edges: RoadEdgeTable | None
    lanes: LaneTable | None
    signals: SignalTable | None

    @property
    def n_rollouts(self) -> int:
        return self.xyzh.shape[0] - 1


def _blocks(groups: list[tuple[int, int]]) -> np.ndarray:
    """Split each [first, last) flat range into blocks of BLOCK consecutive segments (never across groups)."""
    rows = []
    for first, last in groups:
        for b in range(first, last, BLOCK):
            row = np.full(BLOCK, -1, np.int64)
            idx = np.arange(b, min(b + BLOCK, last))
            row[: len(idx)] = idx
            rows.append(row)
    return np.stack(rows) if rows else np.zeros((0, BLOCK), np.int64)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def road_edge_table(polylines: list[np.ndarray]) -> RoadEdgeTable | None:
    """Build the segment table from road-edge polylines (float32 [L, 3] each), as ``tensorize_polylines`` pads them.

    The official code pads every polyline to the longest one; a cyclic polyline wraps to its "last segment" only
    when it is itself of maximal length (else the wrapped neighbour is padding, hence invalid). Copied on purpose.
    """
    polylines = [p for p in polylines if len(p) >= 2]
    if not polylines:
        return None
    max_len = max(len(p) for p in polylines)
    starts, ends, prevs, nexts, groups = [], [], [], [], []
    offset = 0
    for p in polylines:
        n_seg = len(p) - 1
        cyclic = float(np.sum(np.square(p[0] - p[-1]))) < _CYCLIC_TOLERANCE_M2
        wrap = cyclic and len(p) == max_len
        j = np.arange(n_seg)
        prev = np.where(j >= 1, j - 1, (n_seg - 1) if wrap else -1)
        nxt = np.where(j <= n_seg - 2, j + 1, 0 if wrap else -1)
        prevs.append(np.where(prev >= 0, prev + offset, -1))
        nexts.append(np.where(nxt >= 0, nxt + offset, -1))
        starts.append(p[:-1])
        ends.append(p[1:])
        groups.append((offset, offset + n_seg))
        offset += n_seg
    start = np.concatenate(starts).astype(np.float32)
    end = np.concatenate(ends).astype(np.float32)
    prev = np.concatenate(prevs)
    nxt = np.concatenate(nexts)
    ste = (end - start)[:, :2]
    convex_before = _cross(ste[np.maximum(prev, 0)], ste) > 0.0
    convex_after = _cross(ste, ste[np.maximum(nxt, 0)]) > 0.0
    return RoadEdgeTable(start, end, prev, nxt, convex_before, convex_after, _blocks(groups))


def lane_table(polylines: list[np.ndarray], ids: list[int]) -> LaneTable | None:
    """Lane segments as ``_get_nearest_lane_segment_index`` sees the padded lane tensor.

    A segment there is valid when its START point is valid, so every lane shorter than the longest one has one
    extra segment from its last point to the zero padding point (0, 0). Copied on purpose.
    """
    kept = [(p, i) for p, i in zip(polylines, ids) if len(p) >= 2]
    if not kept:
        return None
    max_len = max(len(p) for p, _ in kept)
    starts, ends, lanes, groups = [], [], [], []
    offset = 0
    for k, (p, _) in enumerate(kept):
        xy = p[:, :2].astype(np.float32)
        nxt = np.concatenate([xy[1:], np.zeros((1, 2), np.float32)]) if len(p) < max_len else xy[1:]
        st = xy[: len(nxt)]
        starts.append(st)
        ends.append(nxt)
        lanes.append(np.full(len(st), k, np.int64))
        n_real = len(p) - 1
        groups.append((offset, offset + n_real))
        if len(st) > n_real:  # the phantom segment gets a block of its own: its reach box is huge
            groups.append((offset + n_real, offset + len(st)))
        offset += len(st)
    return LaneTable(
        np.concatenate(starts), np.concatenate(ends), np.concatenate(lanes),
        np.array([i for _, i in kept], np.int64), _blocks(groups),
    )


def _sign_slip_distance(xy: np.ndarray, start: np.ndarray, end: np.ndarray) -> np.ndarray:
    """The official lane distance |(p - s) + t (e - s)| (note the plus), float32, [P, S]."""
    stp = xy[:, None, :] - start[None]
    ste = (end - start)[None]
    den = np.sum(ste * ste, -1)
    num = np.sum(stp * ste, -1)
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.where(den != 0, num / np.where(den != 0, den, 1), 0).astype(np.float32)
    rel = np.clip(rel, 0.0, 1.0)
    return np.linalg.norm(stp + ste * rel[..., None], axis=-1)


def signal_table(scenario, lanes: LaneTable | None, n_steps: int) -> SignalTable | None:
    """Tensorise ``dynamic_map_states`` like ``_tensorize_traffic_signals`` and precompute each stop 'fence'."""
    states = scenario.dynamic_map_states
    if lanes is None or len(states) == 0:
        return None  # metric_features: "Cannot compute red light violations without lanes and traffic signals"
    if len(states) != n_steps:
        # The official feature cannot broadcast signals against the 91 object steps and raises; the harness
        # (niva.wosac.official's guard) scores a failing red-light feature as "no violation". Same here.
        return None
    lane_ids = sorted({ls.lane for st in states for ls in st.lane_states})
    if not lane_ids:
        return None  # only the official dummy signal (UNKNOWN state): never a violation
    k_of = {lid: k for k, lid in enumerate(lane_ids)}
    n_sig = len(lane_ids)
    state = np.zeros((n_steps, n_sig), np.int64)
    stop = np.zeros((n_steps, n_sig, 2), np.float32)
    for t, st in enumerate(states):
        for ls in st.lane_states:
            k = k_of[ls.lane]
            state[t, k] = ls.state
            stop[t, k] = (ls.stop_point.x, ls.stop_point.y)
    lane_index = {int(lid): i for i, lid in reversed(list(enumerate(lanes.lane_ids)))}  # first match wins
    lane_valid = np.array([lid in lane_index for lid in lane_ids])
    fence_start = np.zeros((n_steps, n_sig, 2), np.float32)
    fence_dir = np.zeros((n_steps, n_sig, 2), np.float32)
    for k, lid in enumerate(lane_ids):
        seg = np.nonzero(lanes.lane == lane_index.get(lid, 0))[0]
        d = _sign_slip_distance(stop[:, k], lanes.start[seg], lanes.end[seg])
        best = seg[np.argmin(d, axis=1)]
        fence_start[:, k] = lanes.start[best]
        fence_dir[:, k] = lanes.end[best] - lanes.start[best]
    den = np.sum(fence_dir * fence_dir, -1)
    num = np.sum((stop - fence_start) * fence_dir, -1)
    with np.errstate(divide="ignore", invalid="ignore"):
        stop_rel = np.where(den != 0, num / np.where(den != 0, den, 1), 0).astype(np.float32)
    active = np.isin(state, _STOP_STATES) & lane_valid[None]
    return SignalTable(np.array(lane_ids, np.int64), active, fence_start, fence_dir, stop_rel)


def _track_arrays(scenario) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    n = len(scenario.tracks)
    if n == 0:
        raise FastInputError(f"scenario {scenario.scenario_id}: no tracks")
    t_len = len(scenario.tracks[0].states)
    vals = np.zeros((n, t_len, 7), np.float64)
    valid = np.zeros((n, t_len), bool)
    for i, track in enumerate(scenario.tracks):
        if len(track.states) != t_len:
            raise FastInputError(
                f"scenario {scenario.scenario_id}: tracks[{i}] has {len(track.states)} states, expected {t_len}"
            )
        vals[i] = [(s.center_x, s.center_y, s.center_z, s.heading, s.length, s.width, s.height) for s in track.states]
        valid[i] = [s.valid for s in track.states]
    ids = np.array([t.id for t in scenario.tracks], np.int64)
    types = np.array([t.object_type for t in scenario.tracks], np.int64)
    return ids, types, vals.astype(np.float32), valid


def _polyline(points) -> np.ndarray:
    return np.array([(p.x, p.y, p.z) for p in points], np.float64).astype(np.float32).reshape(-1, 3)


def rollout_arrays(scenario_rollouts, sim_ids: np.ndarray, scenario_id: str) -> np.ndarray:
    """``ScenarioRollouts`` proto (or an object with ``object_id`` [N] and ``trajectory`` [R, N, 80, 4]) ->
    float32 [R, len(sim_ids), 80, 4] in ``sim_ids`` order."""
    if hasattr(scenario_rollouts, "trajectory"):
        traj = np.asarray(scenario_rollouts.trajectory, np.float32)
        pos = {int(o): i for i, o in enumerate(np.asarray(scenario_rollouts.object_id))}
        missing = [int(o) for o in sim_ids if int(o) not in pos]
        if missing:
            raise FastInputError(f"scenario {scenario_id}: rollouts lack sim agents {missing[:5]}")
        return traj[:, [pos[int(o)] for o in sim_ids]]
    scenes = scenario_rollouts.joint_scenes
    if len(scenes) == 0:
        raise FastInputError(f"scenario {scenario_id}: ScenarioRollouts has no joint_scenes")
    out = np.zeros((len(scenes), len(sim_ids), N_FUTURE, 4), np.float32)
    index = {int(o): i for i, o in enumerate(sim_ids)}
    for r, scene in enumerate(scenes):
        seen = np.zeros(len(sim_ids), bool)
        for traj in scene.simulated_trajectories:
            i = index.get(int(traj.object_id))
            if i is None:
                raise FastInputError(
                    f"scenario {scenario_id}: joint_scenes[{r}] has object {traj.object_id}, not a sim agent"
                )
            arr = np.array([traj.center_x, traj.center_y, traj.center_z, traj.heading], np.float32)
            if arr.shape != (4, N_FUTURE):
                raise FastInputError(
                    f"scenario {scenario_id}: joint_scenes[{r}] object {traj.object_id}: "
                    f"{arr.shape[1] if arr.ndim == 2 else '?'} steps, expected {N_FUTURE}"
                )
            out[r, i] = arr.T
            seen[i] = True
        if not seen.all():
            raise FastInputError(
                f"scenario {scenario_id}: joint_scenes[{r}] lacks sim agents {sim_ids[~seen][:5].tolist()}"
            )
    return out


def prepare(scenario, scenario_rollouts) -> PreparedScenario:
    """One scenario + its rollouts -> ``PreparedScenario`` (numpy, float32 as the official code)."""
    sid = scenario.scenario_id
    ids, types, vals, valid = _track_arrays(scenario)
    if vals.shape[1] != N_STEPS:
        raise FastInputError(f"scenario {sid}: {vals.shape[1]} steps, expected {N_STEPS} (train/validation only)")
    sim_rows = np.nonzero(valid[:, CURRENT_TIME_INDEX])[0]
    eval_ids = sorted(
        {scenario.tracks[scenario.sdc_track_index].id}
        | {scenario.tracks[r.track_index].id for r in scenario.tracks_to_predict}
    )
    row_of = {int(ids[r]): int(r) for r in sim_rows}
    missing = [e for e in eval_ids if e not in row_of]
    if missing:
        raise FastInputError(f"scenario {sid}: evaluated objects {missing} are not valid at the current step")
    eval_set = set(eval_ids)
    rows = [row_of[e] for e in eval_ids] + [int(r) for r in sim_rows if int(ids[r]) not in eval_set]
    rows = np.array(rows, np.int64)
    obj_ids = ids[rows]
    sim = rollout_arrays(scenario_rollouts, obj_ids, sid)  # [R, N, 80, 4]
    log = vals[rows]  # [N, 91, 7]
    n_roll = sim.shape[0]
    xyzh = np.empty((n_roll + 1, len(rows), N_STEPS, 4), np.float32)
    xyzh[:] = log[None, :, :, :4]
    xyzh[1:, :, CURRENT_TIME_INDEX + 1 :] = sim
    lwh = log[:, :, 4:7].copy()
    lwh[:, CURRENT_TIME_INDEX + 1 :] = lwh[:, CURRENT_TIME_INDEX : CURRENT_TIME_INDEX + 1]
    v = np.empty((n_roll + 1, len(rows), N_STEPS), bool)
    v[:] = valid[rows][None]
    v[1:, :, CURRENT_TIME_INDEX + 1 :] = True

    edges, lane_polys, lane_ids = [], [], []
    for f in scenario.map_features:
        kind = f.WhichOneof("feature_data")
        if kind == "road_edge":
            edges.append(_polyline(f.road_edge.polyline))
        elif kind == "lane" and f.lane.type == _SURFACE_STREET:
            lane_polys.append(_polyline(f.lane.polyline))
            lane_ids.append(f.id)
    lanes = lane_table(lane_polys, lane_ids)
    return PreparedScenario(
        scenario_id=sid,
        object_id=obj_ids,
        n_eval=len(eval_ids),
        eval_type=types[rows[: len(eval_ids)]],
        xyzh=xyzh,
        lwh=lwh,
        valid=v,
        road_edges=road_edge_table(edges) if edges else None,
        lanes=lanes,
        signals=signal_table(scenario, lanes, N_STEPS),
    )
