"""``ScenarioArrays`` -> NIVA model tensors: agent trajectories, map tokens, traffic-signal tokens; batching.

Everything the model sees is built here (and the agent-step featurisation is shared with the sampler through
:func:`agent_token_features`, so simulated and logged steps are featurised identically). The scene is only
*translated* (by ``origin``, the SDC's position at "now") for float32 precision; no rotation is applied, because the
model is built to be invariant to a global rotation + translation (relative encoding, local-frame features).

Shapes (``B`` scenes, ``N`` agents, ``T`` steps, ``M`` map tokens, ``L`` signal lanes, all padded):

- agents: ``pose`` [B,N,T,4] (x, y, z, heading; world minus ``origin``), ``valid`` [B,N,T], ``size`` [B,N,3]
  (length, width, height: constant per agent [choice]), ``agent_type`` [B,N], ``agent_mask`` [B,N],
  ``is_sim`` [B,N], ``track_index`` [B,N] (row in ``ScenarioArrays.tracks``, -1 padding).
- map: ``map_pose`` [B,M,3] (centre x, y and direction of the token), ``map_feat`` [B,M,2P+1] (the P resampled points
  in the token's own frame / 10 m, and the token length / 10 m), ``map_type`` [B,M], ``map_mask`` [B,M].
- signals: ``sig_pose`` [B,L,3] (stop point and the controlled lane's direction there), ``sig_state`` [B,T,L],
  ``sig_valid`` [B,T,L] (a state other than UNKNOWN at that step).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Protocol, Sequence, runtime_checkable

import numpy as np
import torch

from niva.data.lane_graph import manoeuvre_labels
from niva.data.scenario import MapType, ScenarioArrays, resample_polylines

# Map token type vocabulary: one id per (MapType, subtype). Lane subtypes 0..3, road lines 0..8, road edges 0..2.
_TYPE_OFFSET = {
    MapType.UNSET: 0,
    MapType.LANE: 1,  # +0..3
    MapType.ROAD_LINE: 5,  # +0..8
    MapType.ROAD_EDGE: 14,  # +0..2
    MapType.STOP_SIGN: 17,
    MapType.CROSSWALK: 18,
    MapType.SPEED_BUMP: 19,
    MapType.DRIVEWAY: 20,
}
_SUBTYPE_COUNT = {MapType.LANE: 4, MapType.ROAD_LINE: 9, MapType.ROAD_EDGE: 3}
NUM_MAP_TOKEN_TYPES = 21
AGENT_FEATURE_DIM = 11
MAP_COORD_SCALE = 10.0  # m
MPH = 0.44704  # m/s per mph
SPEED_LIMIT_SCALE = 20.0  # m/s: a lane's speed limit in the map tokens (NivaConfig.speed_limit_features) / this
SPEED_SCALE = 10.0  # m/s


@runtime_checkable
class FeatureConfig(Protocol):
    """The config fields the features read. ``niva.model.config.NivaConfig`` satisfies it; the protocol lives here
    because the data layer must not import the model."""

    @property
    def max_agents(self) -> int: ...  # tracks kept per scene (sim agents first, then nearest)

    @property
    def map_spacing(self) -> float: ...  # m between resampled polyline points

    @property
    def map_points_per_token(self) -> int: ...

    @property
    def max_map_tokens(self) -> int: ...  # map tokens kept per scene (those nearest the agents)


def map_token_type(feature_type: np.ndarray, subtype: np.ndarray) -> np.ndarray:
    """Token type id per feature (int64), folding the subtype into the type."""
    out = np.zeros(len(feature_type), np.int64)
    for t, off in _TYPE_OFFSET.items():
        sel = feature_type == t
        if t in _SUBTYPE_COUNT:
            out[sel] = off + np.clip(subtype[sel].astype(np.int64), 0, _SUBTYPE_COUNT[t] - 1)
        else:
            out[sel] = off
    return out


# ----------------------------------------------------------------------------------------------- agent features


def agent_token_features(
    actions: torch.Tensor, action_valid: torch.Tensor, size: torch.Tensor, action_scale: torch.Tensor, dt: float
) -> torch.Tensor:
    """Per-step continuous agent features [..., 11], all in the agent's own frame (rotation/translation invariant).

    ``actions`` [..., 4] unnormalised (dx, dy, dz, dheading into this step), ``action_valid`` [...], ``size``
    [..., 3] (broadcastable). Features: normalised action (4), action-valid flag, speed / 10 m/s, the direction of
    the velocity relative to the current heading (cos, sin, faded out below ~1 m/s where it is noise), log box size.
    """
    a = actions * action_valid[..., None]
    speed = torch.linalg.vector_norm(a[..., :2], dim=-1) / dt
    direction = torch.atan2(a[..., 1], a[..., 0]) - a[..., 3]  # velocity direction in the frame at t
    fade = torch.tanh(speed)
    size = torch.log1p(size.clamp(min=0.0)).expand(*a.shape[:-1], 3)
    return torch.cat(
        [
            a / action_scale,
            action_valid[..., None].to(a.dtype),
            (speed / SPEED_SCALE)[..., None],
            (torch.cos(direction) * fade)[..., None],
            (torch.sin(direction) * fade)[..., None],
            size,
        ],
        dim=-1,
    )


# ----------------------------------------------------------------------------------------------- scene context
CONTEXT_FEATURE_DIM = 5
LEADER_RANGE = 60.0  # m ahead that a leader or a stop line is looked for
RED_STATES = (1, 2, 4, 5, 7, 8)  # TrafficSignalLaneState: ARROW_STOP/CAUTION, STOP, CAUTION, FLASHING_STOP/CAUTION
STOP_STATES = (1, 4, 7)  # ARROW_STOP, STOP, FLASHING_STOP: the states a crossing violates (WOSAC's red light)


def nearest_leader(pose: torch.Tensor, valid: torch.Tensor, size: torch.Tensor, max_heading: float | None = None
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The nearest valid agent ahead in each agent's corridor at each step: ``(has [B,T,N], bumper gap [B,T,N] in
    m, leader index [B,T,N])`` for poses [B,N,T,4], ``valid`` [B,N,T], ``size`` [B,N,3] (length, width, height).
    Ahead: 0 < longitudinal offset < ``LEADER_RANGE`` in the agent's frame, lateral offset under half the two
    widths + 0.3 m. ``max_heading`` (rad): only agents whose heading differs from the agent's by at most this
    count (None = any heading; the model's features use any)."""
    B, N, T, _ = pose.shape
    h = pose[..., 3]
    xt, yt = pose[..., 0].transpose(1, 2), pose[..., 1].transpose(1, 2)
    dx = xt[:, :, None, :] - xt[:, :, :, None]
    dy = yt[:, :, None, :] - yt[:, :, :, None]
    ct, st = torch.cos(h).transpose(1, 2)[..., None], torch.sin(h).transpose(1, 2)[..., None]
    lx = ct * dx + st * dy
    ly = -st * dx + ct * dy
    width, length = size[..., 1], size[..., 0]  # [B,N]
    corridor = 0.5 * (width[:, None, :, None] + width[:, None, None, :]) + 0.3
    vt = valid.transpose(1, 2)
    cand = (vt[:, :, None, :] & vt[:, :, :, None] & (lx > 0) & (lx < LEADER_RANGE) & (ly.abs() < corridor)
            & ~torch.eye(N, dtype=torch.bool, device=pose.device))
    if max_heading is not None:
        ht = h.transpose(1, 2)  # [B,T,N]
        dh = torch.remainder(ht[:, :, None, :] - ht[:, :, :, None] + math.pi, 2 * math.pi) - math.pi
        cand &= dh.abs() <= max_heading
    near, j = torch.where(cand, lx, torch.full_like(lx, float("inf"))).min(-1)  # [B,T,N]
    has = torch.isfinite(near)
    gap = near - 0.5 * (length[:, None, :] + length.gather(1, j.reshape(B, -1)).reshape(B, T, N))
    return has, gap, j


def context_features(pose: torch.Tensor, valid: torch.Tensor, size: torch.Tensor, sig_pose: torch.Tensor | None,
                     sig_state: torch.Tensor | None, t0: int = 0, dt: float = 0.1) -> torch.Tensor:
    """Per agent-step features of what lies ahead [B,N,T,5] [choice beyond the paper, ``NivaConfig.leader_features``]:
    a leader flag, the bumper gap to the nearest valid agent ahead in the agent's corridor / 20 m (3 = none within
    60 m), the leader's longitudinal speed minus the agent's own / 10 m/s, a red-or-yellow-stop-line-ahead flag and
    its distance / 20 m (3 = none).

    Why: car following and stopping at a red light are what a closed loop must get right to avoid collisions and
    violations, and a small model trained for minutes learns them from attention over raw neighbours only
    slowly; these few numbers make the relation direct. They are computed from the poses of ALL agents at each
    step (``pose`` [B,N,T,4], ``valid``, ``size`` [B,N,3]) and the signal states of that step (``sig_pose``
    [B,L,3], ``sig_state`` [B,Ts,L], row ``t0 + t`` clamped), identically for logged and simulated steps.
    """
    B, N, T, _ = pose.shape
    h = pose[..., 3]
    c, s = torch.cos(h), torch.sin(h)
    vel = torch.zeros_like(pose[..., :2])
    ok = valid[..., 1:] & valid[..., :-1]
    vel[..., 1:, :] = torch.where(ok[..., None], (pose[..., 1:, :2] - pose[..., :-1, :2]) / dt,
                                  torch.zeros_like(vel[..., 1:, :]))
    own = vel[..., 0] * c + vel[..., 1] * s  # [B,N,T] longitudinal speed
    ct, st = c.transpose(1, 2)[..., None], s.transpose(1, 2)[..., None]
    has, gap, j = nearest_leader(pose, valid, size)
    near = gap
    velt = vel.transpose(1, 2)  # [B,T,N,2]
    lead_v = velt.gather(2, j[..., None].expand(B, T, N, 2))
    lead_long = lead_v[..., 0] * ct[..., 0] + lead_v[..., 1] * st[..., 0]
    rel = torch.where(has, lead_long - own.transpose(1, 2), torch.zeros_like(near))
    gap_f = torch.where(has, (gap / 20.0).clamp(-1.0, 3.0), torch.full_like(near, 3.0))
    feats = [has.float(), gap_f, (rel / 10.0).clamp(-3.0, 3.0)]
    if sig_pose is None or sig_state is None or sig_pose.shape[1] == 0:
        feats += [torch.zeros_like(near), torch.full_like(near, 3.0)]
    else:
        Ts = sig_state.shape[1]
        rows = (torch.arange(T, device=pose.device) + t0).clamp(max=Ts - 1)
        has_s, sd = stop_line_ahead(pose, sig_pose, sig_state[:, rows])
        feats += [has_s.float(), torch.where(has_s, sd / 20.0, torch.full_like(sd, 3.0))]
    out = torch.stack(feats, dim=-1).transpose(1, 2)  # [B,N,T,5]
    return out * valid[..., None]


def stop_line_ahead(pose: torch.Tensor, sig_pose: torch.Tensor, state: torch.Tensor,
                    states: tuple[int, ...] = RED_STATES) -> tuple[torch.Tensor, torch.Tensor]:
    """The nearest stop line ahead whose signal is in ``states`` (default red or yellow): ``(has [B,T,N], distance
    [B,T,N] in m from the agent's centre along its heading)`` for poses [B,N,T,4], ``sig_pose`` [B,L,3] (stop point
    and the controlled lane's direction) and the signal states of each step ``state`` [B,T,L]. Ahead: 0 < along <
    ``LEADER_RANGE``, within 2.5 m sideways, the lane facing the agent's way (cos > 0.7). What the leader features
    read, and the sampler's red-light rule."""
    xt, yt, ht = (pose[..., i].transpose(1, 2) for i in (0, 1, 3))  # [B,T,N]
    ct, st = torch.cos(ht)[..., None], torch.sin(ht)[..., None]
    lit = torch.zeros_like(state, dtype=torch.bool)
    for r in states:
        lit |= state == r
    sx = sig_pose[:, None, None, :, 0] - xt[..., None]  # [B,T,N,L]
    sy = sig_pose[:, None, None, :, 1] - yt[..., None]
    slx = ct * sx + st * sy
    sly = -st * sx + ct * sy
    facing = torch.cos(sig_pose[:, None, None, :, 2] - ht[..., None]) > 0.7
    ahead = lit[:, :, None, :] & facing & (slx > 0) & (slx < LEADER_RANGE) & (sly.abs() < 2.5)
    sd = torch.where(ahead, slx, torch.full_like(slx, float("inf"))).min(-1).values
    return torch.isfinite(sd), sd


LANE_FEATURE_DIM = 4
LANE_TOKEN_TYPES = (1, 2, 3, 4)  # map token types of lane centres (MapType.LANE + subtype)
ROAD_EDGE_TOKEN_TYPES = tuple(_TYPE_OFFSET[MapType.ROAD_EDGE] + k for k in range(_SUBTYPE_COUNT[MapType.ROAD_EDGE]))
# RoadLine.RoadLineType SOLID_SINGLE_YELLOW (6), SOLID_DOUBLE_YELLOW (7): the centre lines traffic does not cross
SOLID_YELLOW_LINE_TYPES = (6, 7)
CENTRE_LINE_TOKEN_TYPES = tuple(_TYPE_OFFSET[MapType.ROAD_LINE] + k for k in SOLID_YELLOW_LINE_TYPES)


def lane_mask(map_type: torch.Tensor, map_mask: torch.Tensor) -> torch.Tensor:
    """bool [B,M]: the map tokens that are lane centres."""
    lane = torch.zeros_like(map_mask)
    for t in LANE_TOKEN_TYPES:
        lane |= map_type == t
    return lane & map_mask


def road_edge_token_mask(map_type: torch.Tensor, map_mask: torch.Tensor) -> torch.Tensor:
    """bool [B,M]: the map tokens that are road edges (the sampler's road-keeping rule, ``niva.sim.road_guard``)."""
    edge = torch.zeros_like(map_mask)
    for t in ROAD_EDGE_TOKEN_TYPES:
        edge |= map_type == t
    return edge & map_mask


def centre_line_token_mask(map_type: torch.Tensor, map_mask: torch.Tensor) -> torch.Tensor:
    """bool [B,M]: the map tokens that are solid yellow centre lines (the sampler's centre-line rule)."""
    line = torch.zeros_like(map_mask)
    for t in CENTRE_LINE_TOKEN_TYPES:
        line |= map_type == t
    return line & map_mask


def lane_features(pose: torch.Tensor, valid: torch.Tensor, map_pose: torch.Tensor, lanes: torch.Tensor,
                  speed: torch.Tensor | None = None) -> torch.Tensor:
    """Per agent-step lane-relative features [B,N,T,4] [choice beyond the paper, ``NivaConfig.lane_features``]: a
    found flag, the signed lateral offset from the nearest lane centre running the agent's way / 2 m, that lane's
    direction minus the heading / 0.5 rad, and the direction of the lane ~8-20 m ahead minus the heading / 0.5 rad
    (the curve or turn to come). Why: keeping to a lane is the first thing a closed loop must get right, and a
    small model finds the right one among its nearest map tokens only slowly; the numbers make it a feedback a
    controller would use. Lane tokens are ~7 m segments (``map_pose`` [B,M,3]: centre and direction; ``lanes``
    [B,M] bool); computed identically for logged and simulated steps. ``speed`` [B,M] (the map tokens' speed-limit
    column, ``NivaConfig.speed_limit_features``): a fifth feature, that lane's speed limit (the column's value, 0
    where no lane is found) -> [B,N,T,5]."""
    B, N, T, _ = pose.shape
    x, y, h = pose[..., 0], pose[..., 1], pose[..., 3]  # [B,N,T]
    cx, cy, cd = (map_pose[:, None, None, :, k] for k in range(3))  # [B,1,1,M]
    ex, ey = x[..., None] - cx, y[..., None] - cy  # agent - token centre
    c, s = torch.cos(h)[..., None], torch.sin(h)[..., None]
    lx = -(c * ex + s * ey)  # token centre ahead of the agent (agent frame)
    ly = -(-s * ex + c * ey)
    dth = torch.remainder(cd - h[..., None] + math.pi, 2 * math.pi) - math.pi
    offset = torch.cos(cd) * ey - torch.sin(cd) * ex  # agent left of the lane line: positive
    lane = lanes[:, None, None, :]
    near = lane & (dth.abs() < 0.8) & (lx.abs() < 6.0) & (ly.abs() < 4.0)
    score = torch.where(near, offset.abs() + lx.abs() * 0.1, torch.full_like(offset, float("inf")))
    best, j = score.min(-1)
    found = torch.isfinite(best)
    off = offset.gather(-1, j[..., None])[..., 0]
    err = dth.gather(-1, j[..., None])[..., 0]
    ahead = lane & (lx > 8.0) & (lx < 20.0) & (ly.abs() < 6.0) & (dth.abs() < 1.3)
    a_score = torch.where(ahead, ly.abs(), torch.full_like(ly, float("inf")))
    a_best, ja = a_score.min(-1)
    a_err = torch.where(torch.isfinite(a_best), dth.gather(-1, ja[..., None])[..., 0], err)
    zero = torch.zeros_like(off)
    feats = [found.float(), torch.where(found, (off / 2.0).clamp(-2, 2), zero),
             torch.where(found, (err / 0.5).clamp(-3, 3), zero),
             torch.where(found | torch.isfinite(a_best), (a_err / 0.5).clamp(-3, 3), zero)]
    if speed is not None:
        limit = speed[:, None, None, :].expand(B, N, T, -1).gather(-1, j[..., None])[..., 0]
        feats.append(torch.where(found, limit.to(off.dtype), zero))
    return torch.stack(feats, dim=-1) * valid[..., None]


# ----------------------------------------------------------------------------------------------- one scene


@dataclass
class SceneFeatures:
    """Unpadded model inputs of one scenario (numpy), the unit a Dataset returns and ``collate`` batches."""

    scenario_id: str
    origin: np.ndarray  # float64 [3]
    current_index: int
    pose: np.ndarray  # float32 [N, T, 4]
    valid: np.ndarray  # bool [N, T]
    size: np.ndarray  # float32 [N, 3]
    agent_type: np.ndarray  # int64 [N]
    is_sim: np.ndarray  # bool [N]
    track_index: np.ndarray  # int64 [N]
    map_pose: np.ndarray  # float32 [M, 3]
    map_feat: np.ndarray  # float32 [M, 2P+1]
    map_type: np.ndarray  # int64 [M]
    sig_pose: np.ndarray  # float32 [L, 3]
    sig_state: np.ndarray  # int64 [T, L]
    sig_valid: np.ndarray  # bool [T, L]
    # int64 [N]: each agent's lane-graph manoeuvre label (index into lane_graph.MANOEUVRES, -1 = none); only where
    # the dataset was asked for labels (training with NivaConfig.intention_labels="lane_graph")
    intention_label: np.ndarray | None = None


def _agent_order(arr: ScenarioArrays, max_agents: int) -> np.ndarray:
    """Track indices to keep: sim agents first, then the rest, each by distance to the SDC at "now"."""
    tr = arr.tracks
    n = tr.num_tracks
    has_any = tr.valid.any(axis=1)
    t_now = min(arr.current_time_index, tr.num_steps - 1)
    sdc = arr.sdc_index if 0 <= arr.sdc_index < n else 0
    centre = np.array([tr.x[sdc, t_now], tr.y[sdc, t_now]], np.float64) if n else np.zeros(2)
    # position of each track at its valid step nearest to "now"
    steps = np.arange(tr.num_steps)
    gap = np.where(tr.valid, np.abs(steps[None, :] - t_now), 10**6)
    near = gap.argmin(axis=1) if n else np.zeros(0, np.int64)
    px = tr.x[np.arange(n), near]
    py = tr.y[np.arange(n), near]
    dist = np.hypot(px - centre[0], py - centre[1])
    key = np.where(arr.is_sim_agent, 0.0, 1e9) + dist
    order = np.argsort(key, kind="stable")
    order = order[has_any[order]]
    return order[:max_agents]


def _agent_size(tr, idx: np.ndarray, t_now: int) -> np.ndarray:
    """Box size per agent: at "now" when valid, else the median over valid steps."""
    sizes = np.stack([tr.length[idx], tr.width[idx], tr.height[idx]], axis=-1)  # [n, T, 3]
    valid = tr.valid[idx]
    out = np.zeros((len(idx), 3), np.float32)
    for k in range(len(idx)):
        if valid[k, t_now]:
            out[k] = sizes[k, t_now]
        elif valid[k].any():
            out[k] = np.median(sizes[k, valid[k]], axis=0)
    return np.maximum(out, 0.0)


def _resampled(map_, spacing: float):
    """The map at ``spacing`` (the cache already stores it resampled: then it is returned as is)."""
    return map_ if spacing <= 0 or map_.spacing == spacing else resample_polylines(map_, spacing)


def _map_tokens(m, origin: np.ndarray, points_per_token: int):
    """Split every resampled polyline into tokens of ``points_per_token`` points (consecutive tokens share an end
    point). Returns centres [M,2], directions [M], local points [M,P,2], lengths [M], type ids [M], the lane token
    mask [M] and the feature index [M]."""
    types = map_token_type(m.feature_type, m.feature_subtype)
    polygon = m.is_polygon()
    P = points_per_token
    centres, dirs, local, lengths, ttype, fidx = [], [], [], [], [], []
    for f in range(m.num_features):
        pts = m.points[m.start[f] : m.start[f + 1], :2].astype(np.float64) - origin[:2]
        if len(pts) == 0:
            continue
        if polygon[f] and len(pts) > 2:
            pts = np.concatenate([pts, pts[:1]])  # close the ring so its last side is a token too
        step = P - 1
        starts = range(0, max(len(pts) - 1, 1), step)
        for s in starts:
            seg = pts[s : s + P]
            if len(seg) < P:
                seg = np.concatenate([seg, np.repeat(seg[-1:], P - len(seg), axis=0)])
            d = seg[-1] - seg[0]
            length = float(np.hypot(*d))
            centres.append(seg.mean(axis=0))
            dirs.append(math.atan2(d[1], d[0]) if length > 1e-6 else np.nan)
            lengths.append(length)
            local.append(seg)
            ttype.append(types[f])
            fidx.append(f)
    if not centres:
        z2 = np.zeros((0, 2))
        return (z2, np.zeros(0), np.zeros((0, P, 2)), np.zeros(0), np.zeros(0, np.int64), np.zeros(0, bool),
                np.zeros(0, np.int64))
    centres = np.asarray(centres)
    dirs = np.asarray(dirs)
    local = np.asarray(local)
    is_lane = np.isin(np.asarray(ttype), np.arange(1, 5))
    # Point-like tokens (stop signs) take the direction of the nearest oriented lane token, so no token needs an
    # absolute "world" direction (keeps the scene rotation-equivariant).
    oriented = ~np.isnan(dirs)
    if (~oriented).any():
        ref = np.flatnonzero(oriented & is_lane)
        if len(ref) == 0:
            ref = np.flatnonzero(oriented)
        for k in np.flatnonzero(~oriented):
            if len(ref):
                j = ref[np.argmin(np.hypot(*(centres[ref] - centres[k]).T))]
                dirs[k] = dirs[j]
            else:
                dirs[k] = 0.0
    c, s = np.cos(dirs), np.sin(dirs)
    rel = local - centres[:, None, :]
    loc = np.stack([c[:, None] * rel[..., 0] + s[:, None] * rel[..., 1],
                    -s[:, None] * rel[..., 0] + c[:, None] * rel[..., 1]], -1)
    return centres, dirs, loc, np.asarray(lengths), np.asarray(ttype, np.int64), is_lane, np.asarray(fidx, np.int64)


def scene_features(arr: ScenarioArrays, cfg: FeatureConfig) -> SceneFeatures:
    """Model inputs of one scenario under config ``cfg`` (e.g. a ``NivaConfig``: spacing, token sizes, caps)."""
    tr = arr.tracks
    T = tr.num_steps
    t_now = min(arr.current_time_index, T - 1)
    idx = _agent_order(arr, cfg.max_agents)
    sdc = arr.sdc_index if 0 <= arr.sdc_index < tr.num_tracks else 0
    if tr.num_tracks and tr.valid[sdc, t_now]:
        origin = np.array([tr.x[sdc, t_now], tr.y[sdc, t_now], tr.z[sdc, t_now]], np.float64)
    elif len(idx):
        k = idx[0]
        t = int(np.flatnonzero(tr.valid[k])[0])
        origin = np.array([tr.x[k, t], tr.y[k, t], tr.z[k, t]], np.float64)
    else:
        origin = np.zeros(3)
    valid = tr.valid[idx]
    pose = np.stack(
        [tr.x[idx] - origin[0], tr.y[idx] - origin[1], tr.z[idx] - origin[2], tr.heading[idx]], axis=-1
    ).astype(np.float32)
    pose = np.where(valid[..., None], pose, 0.0).astype(np.float32)

    rmap = _resampled(arr.map, cfg.map_spacing)
    centres, dirs, local, lengths, ttype, is_lane, fidx = _map_tokens(rmap, origin, cfg.map_points_per_token)
    if len(centres) > cfg.max_map_tokens:
        # keep the tokens nearest to any kept agent at its valid step nearest to "now"
        cur = pose[:, t_now, :2][valid[:, t_now]] if valid[:, t_now].any() else np.zeros((1, 2), np.float32)
        d = np.min(np.hypot(centres[:, None, 0] - cur[None, :, 0], centres[:, None, 1] - cur[None, :, 1]), axis=1)
        keep = np.sort(np.argsort(d, kind="stable")[: cfg.max_map_tokens])
        centres, dirs, local, lengths, ttype, is_lane, fidx = (
            a[keep] for a in (centres, dirs, local, lengths, ttype, is_lane, fidx))
    map_pose = np.concatenate([centres, dirs[:, None]], axis=1).astype(np.float32).reshape(-1, 3)
    P2 = 2 * cfg.map_points_per_token
    columns = [local.reshape(len(local), P2) / MAP_COORD_SCALE, lengths.reshape(-1, 1) / MAP_COORD_SCALE]
    if getattr(cfg, "speed_limit_features", False):  # NivaConfig.speed_limit_features: the lane's limit, last
        limit = rmap.speed_limit_mph[fidx] * MPH / SPEED_LIMIT_SCALE if len(fidx) else np.zeros(0)
        columns.append(np.where(is_lane, limit, 0.0).reshape(-1, 1))
    map_feat = np.concatenate(columns, axis=1).astype(np.float32)

    # signals: stop point + direction of the controlled lane at the stop point
    sig = arr.signals
    L = sig.num_lanes
    sig_pose = np.zeros((L, 3), np.float32)
    sig_ok = np.zeros(L, bool)
    lane_pts = rmap
    fid_to_f = {int(f): k for k, f in enumerate(arr.map.feature_id)}
    for j in range(L):
        sp = sig.stop_point[j]
        if not np.all(np.isfinite(sp)):
            continue
        p = sp[:2].astype(np.float64) - origin[:2]
        heading = None
        f = fid_to_f.get(int(sig.lane_id[j]))
        if f is not None:
            pts = lane_pts.points[lane_pts.start[f] : lane_pts.start[f + 1], :2].astype(np.float64) - origin[:2]
            if len(pts) >= 2:
                k = int(np.argmin(np.hypot(*(pts - p).T)))
                a, b = pts[max(k - 1, 0)], pts[min(k + 1, len(pts) - 1)]
                if np.hypot(*(b - a)) > 1e-6:
                    heading = math.atan2(b[1] - a[1], b[0] - a[0])
        if heading is None and len(centres):
            ref = np.flatnonzero(is_lane) if is_lane.any() else np.arange(len(centres))
            heading = float(dirs[ref[np.argmin(np.hypot(*(centres[ref] - p).T))]])
        sig_pose[j] = (p[0], p[1], heading or 0.0)
        sig_ok[j] = True
    state = sig.state.astype(np.int64).reshape(T, L)
    sig_valid = (state > 0) & sig_ok[None, :]
    return SceneFeatures(
        scenario_id=arr.scenario_id,
        origin=origin,
        current_index=int(arr.current_time_index),
        pose=pose,
        valid=valid.copy(),
        size=_agent_size(tr, idx, t_now),
        agent_type=tr.object_type[idx].astype(np.int64),
        is_sim=arr.is_sim_agent[idx].copy(),
        track_index=idx.astype(np.int64),
        map_pose=map_pose,
        map_feat=map_feat,
        map_type=ttype.astype(np.int64),
        sig_pose=sig_pose,
        sig_state=state,
        sig_valid=sig_valid,
    )


# ----------------------------------------------------------------------------------------------- batching


def take_agents(x: torch.Tensor, index: torch.Tensor, dim: int) -> torch.Tensor:
    """``x`` (batch first) restricted to agents ``index`` [B, N'] along its agent dimension ``dim``."""
    shape = [index.shape[0]] + [1] * (x.dim() - 1)
    shape[dim] = index.shape[1]
    return torch.take_along_dim(x, index.reshape(shape), dim=dim)


@dataclass
class NivaBatch:
    """A padded batch of scenes as torch tensors (see the module docstring for shapes)."""

    scenario_id: list[str]
    origin: torch.Tensor
    current_index: torch.Tensor  # int64 [B]
    pose: torch.Tensor
    valid: torch.Tensor
    size: torch.Tensor
    agent_type: torch.Tensor
    agent_mask: torch.Tensor
    is_sim: torch.Tensor
    track_index: torch.Tensor
    map_pose: torch.Tensor
    map_feat: torch.Tensor
    map_type: torch.Tensor
    map_mask: torch.Tensor
    sig_pose: torch.Tensor
    sig_state: torch.Tensor
    sig_valid: torch.Tensor
    intention_label: torch.Tensor | None = None  # int64 [B, N], -1 = no label (SceneFeatures.intention_label)

    def to(self, device) -> "NivaBatch":
        return dataclasses.replace(
            self, **{f.name: getattr(self, f.name).to(device) for f in dataclasses.fields(self)
                     if isinstance(getattr(self, f.name), torch.Tensor)}
        )

    @property
    def num_scenes(self) -> int:
        return self.pose.shape[0]

    def repeat(self, r: int) -> "NivaBatch":
        """Each scene repeated ``r`` times consecutively (scene-major): B -> B*r (e.g. for 32 rollouts)."""
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            out[f.name] = v.repeat_interleave(r, dim=0) if isinstance(v, torch.Tensor) else \
                None if v is None else [s for s in v for _ in range(r)]
        return NivaBatch(**out)

    def select_agents(self, index: torch.Tensor) -> "NivaBatch":
        """Agents ``index`` [B, N'] (long, into N) of each scene, in that order; map and signals unchanged."""
        def take(x: torch.Tensor) -> torch.Tensor:
            return take_agents(x, index, dim=1)

        return dataclasses.replace(
            self, pose=take(self.pose), valid=take(self.valid), size=take(self.size), agent_type=take(self.agent_type),
            agent_mask=take(self.agent_mask), is_sim=take(self.is_sim), track_index=take(self.track_index),
            intention_label=None if self.intention_label is None else take(self.intention_label),
        )

    def truncate(self, num_steps: int) -> "NivaBatch":
        """Only the first ``num_steps`` steps (e.g. the history for a rollout)."""
        return dataclasses.replace(
            self, pose=self.pose[:, :, :num_steps], valid=self.valid[:, :, :num_steps],
            sig_state=self.sig_state[:, :num_steps], sig_valid=self.sig_valid[:, :num_steps],
        )


def _pad(arrays: Sequence[np.ndarray], shape: tuple[int, ...], fill, dtype) -> torch.Tensor:
    out = np.full((len(arrays),) + shape, fill, dtype=dtype)
    for i, a in enumerate(arrays):
        out[(i,) + tuple(slice(0, s) for s in a.shape)] = a
    return torch.from_numpy(out)


def collate(scenes: Sequence[SceneFeatures]) -> NivaBatch:
    """Pad a list of scenes to one :class:`NivaBatch` (the DataLoader ``collate_fn``)."""
    N = max(1, max(len(s.agent_type) for s in scenes))
    T = max(s.pose.shape[1] for s in scenes)
    M = max(1, max(len(s.map_type) for s in scenes))
    L = max(1, max(s.sig_pose.shape[0] for s in scenes))
    F = scenes[0].map_feat.shape[1]
    return NivaBatch(
        scenario_id=[s.scenario_id for s in scenes],
        origin=torch.from_numpy(np.stack([s.origin for s in scenes])),
        current_index=torch.tensor([s.current_index for s in scenes], dtype=torch.long),
        pose=_pad([s.pose for s in scenes], (N, T, 4), 0.0, np.float32),
        valid=_pad([s.valid for s in scenes], (N, T), False, bool),
        size=_pad([s.size for s in scenes], (N, 3), 0.0, np.float32),
        agent_type=_pad([s.agent_type for s in scenes], (N,), 0, np.int64),
        agent_mask=_pad([np.ones(len(s.agent_type), bool) for s in scenes], (N,), False, bool),
        is_sim=_pad([s.is_sim for s in scenes], (N,), False, bool),
        track_index=_pad([s.track_index for s in scenes], (N,), -1, np.int64),
        map_pose=_pad([s.map_pose for s in scenes], (M, 3), 0.0, np.float32),
        map_feat=_pad([s.map_feat for s in scenes], (M, F), 0.0, np.float32),
        map_type=_pad([s.map_type for s in scenes], (M,), 0, np.int64),
        map_mask=_pad([np.ones(len(s.map_type), bool) for s in scenes], (M,), False, bool),
        sig_pose=_pad([s.sig_pose for s in scenes], (L, 3), 0.0, np.float32),
        sig_state=_pad([s.sig_state for s in scenes], (T, L), 0, np.int64),
        sig_valid=_pad([s.sig_valid for s in scenes], (T, L), False, bool),
        intention_label=None if any(s.intention_label is None for s in scenes) else
        _pad([s.intention_label for s in scenes], (N,), -1, np.int64),
    )


def attach_intention_labels(scene: SceneFeatures, arr: ScenarioArrays) -> SceneFeatures:
    """``scene`` (changed in place and returned) with its agents' weak intention labels read off the lane graph
    (``lane_graph.manoeuvre_labels`` of ``arr``, the scenario it was made from): what training with
    ``NivaConfig.intention_labels="lane_graph"`` feeds, and what inference from a logged future reads."""
    scene.intention_label = manoeuvre_labels(arr, scene.track_index)
    return scene


class FeatureDataset(torch.utils.data.Dataset):
    """Wraps any ``Dataset`` / sequence of ``ScenarioArrays`` (e.g. ``ScenarioCache``) into ``SceneFeatures``.
    ``labels``: also give each scene its agents' lane-graph manoeuvre labels (``lane_graph.manoeuvre_labels``,
    computed once per scene and kept: about 10 ms a scene)."""

    def __init__(self, scenarios, cfg: FeatureConfig, indices: Sequence[int] | None = None, labels: bool = False):
        self.scenarios = scenarios
        self.cfg = cfg
        self.indices = list(range(len(scenarios))) if indices is None else list(indices)
        self.labels = labels
        self._label_cache: dict[int, np.ndarray] = {}

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int) -> SceneFeatures:
        arr = self.scenarios[self.indices[i]]
        try:
            scene = scene_features(arr, self.cfg)
            if self.labels and i in self._label_cache:
                scene.intention_label = self._label_cache[i]
            elif self.labels:
                self._label_cache[i] = attach_intention_labels(scene, arr).intention_label
            return scene
        except Exception as exc:  # name the scenario in the error
            raise RuntimeError(f"features of scenario {getattr(arr, 'scenario_id', '?')!r} "
                               f"(index {self.indices[i]}): {exc}") from exc
