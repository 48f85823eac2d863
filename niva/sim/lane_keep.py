"""The sampler's optional lane-keeping rule: a vehicle that has drifted off its lane's centre is steered back.

Why: the diagnosis of README "Levers" traces most of the remaining minADE to speed, and most of the lost speed to
the lateral drift of the learned model in closed loop: a car that wanders half a lane over becomes the leader of
the car in the next lane, or meets the oncoming traffic across the centre line, and the safety gap stops both -
the queues behind those stops are what halves the fast vehicles' speed by the end of a rollout (8.7 -> 3.1 m/s
against the log's 8.8 -> 7.0). The road guard and the centre-line guard only keep a box from crossing a line; they
do not bring it back. This rule does, like a driver's lane-keeping assist: per vehicle and step, the nearest lane
centre running its way (within ``MAX_HEADING`` and ``MAX_OFFSET``) gives its signed lateral offset ``e`` and the
heading error ``dth``; beyond a dead zone the sampled heading change is blended towards the pure-pursuit one,
``2 sin(alpha) / L`` times the step's length with ``alpha = dth - atan(e / L)`` the bearing of the lane point ``L``
ahead (``L`` = the distance driven in ``LOOKAHEAD_S``, at least ``MIN_LOOKAHEAD`` m), with a weight rising from 0 at
``dead_zone`` to ``gain`` at twice it, within the kinematic curvature bound. Pure pursuit turns along an arc, not
in one step: measured, a first version that blended towards the whole heading correction ``alpha`` at once lowered
minADE as much but cost the angular-acceleration likelihood 0.055. Inside the
dead zone the model steers alone, so its lane changes and turns start as it samples them; a lane change that goes
on is pulled towards whichever lane is nearer, which is the target lane from half-way. A rule on top of the
learned model like the safety gap, off by default (``SamplerOptions.lane_keep`` = 0), measured on its own.

Lane centres are the whole map's vehicle lanes (freeway and surface street, not bike lanes) where the caller hands
them (``NivaPolicy`` does, :func:`scene_lane_segments`), else the scene's lane map tokens.
"""

from __future__ import annotations

import numpy as np
import torch

from niva.data.features import lane_mask
from niva.data.scenario import MapType
from niva.model.actions import STANDSTILL_DH, wrap_angle
from niva.sim.road_guard import (
    EdgeSegments,
    nearest_segment_index,
    road_edge_segments,
    segments_from_polylines,
    stack_rows,
    take_segments,
)

MAX_HEADING = 0.8  # rad: lanes running more across than this are not the agent's
MAX_OFFSET = 2.5  # m: further from every lane of its way an agent is not on a lane (a junction interior, a kerb)
LOOKAHEAD_S = 1.0  # s of driving the pure-pursuit point lies ahead ...
MIN_LOOKAHEAD = 4.0  # ... but never nearer than this (m): a slow car steers back gently too
SEGMENT_M = 1.5  # m: lane polylines are thinned to about this spacing (smooth; the work is per segment)
CANDIDATES = 32  # segments kept per agent before the heading filter (several lanes' worth, metres of each)
REFRESH_STEPS = 4  # the sampler searches every segment of the map this often, the candidates in between
VEHICLE_LANE_SUBTYPES = (1, 2)  # LaneCenter.Type FREEWAY, SURFACE_STREET (3 = bike lane)


def _thin(points: np.ndarray, spacing: float) -> np.ndarray:
    """Every point of the polyline [P,2] that starts a new ``spacing`` of arc length, and the last one."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    keep = np.concatenate([[True], np.diff(np.floor(arc / spacing)) > 0])
    keep[-1] = True
    return points[keep]


def scene_lane_segments(maps, origins: torch.Tensor) -> EdgeSegments:
    """The vehicle lane centres of each scene's map (``MapPolylines``, world frame) as directed segments in the
    model frame (minus ``origins`` [B, >=2]), rows padded to the longest."""
    rows = []
    for m, origin in zip(maps, origins):
        polys = []
        wanted = (m.feature_type == MapType.LANE) & np.isin(m.feature_subtype, VEHICLE_LANE_SUBTYPES)
        o = origin[:2].double().cpu().numpy()
        for f in np.nonzero(wanted)[0]:
            pts = np.asarray(m.points[m.start[f]: m.start[f + 1], :2], dtype=np.float64)
            if len(pts) >= 2:
                polys.append(torch.as_tensor(_thin(pts - o, SEGMENT_M), dtype=torch.float32))
        rows.append(segments_from_polylines(polys) if polys else None)
    return stack_rows(rows, origins.device)


def token_lane_segments(batch) -> EdgeSegments:
    """The fallback: lane centres from the scene's lane map tokens (``NivaBatch``), one row per scene."""
    return road_edge_segments(batch, lane_mask)


def lane_candidates(pose: torch.Tensor, segs: EdgeSegments, ahead: torch.Tensor | None = None,
                    k: int = CANDIDATES) -> torch.Tensor:
    """Indices [R,N,k] of the ``k`` lane segments nearest each pose [R,N,4] in its row, or nearest the point
    ``ahead`` [R,N] m in front of it (where it will be half-way to the next search). Why: the search over every
    segment of the map is most of the rule's cost; a car moves a few metres in ``REFRESH_STEPS`` steps, so the
    sampler searches that often and looks up the candidates in between (tested: the same offsets)."""
    p = pose[..., :2]
    if ahead is not None:
        p = p + ahead[..., None] * torch.stack([torch.cos(pose[..., 3]), torch.sin(pose[..., 3])], dim=-1)
    return nearest_segment_index(p, segs, k)


def lane_offsets(pose: torch.Tensor, segs: EdgeSegments, candidates: torch.Tensor | None = None
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """For poses [R,N,4]: (found [R,N] bool, signed lateral offset from the nearest lane centre running their way
    [R,N] m, left positive, that lane's direction minus the heading [R,N] rad). ``candidates`` [R,N,k]: the
    segments to look among (:func:`lane_candidates`; default, searched now)."""
    R, N = pose.shape[:2]
    local = take_segments(segs, lane_candidates(pose, segs) if candidates is None else candidates)  # rows R*N
    p = pose[..., :2].reshape(R * N, 1, 2)
    d = local.end - local.start
    length = d.norm(dim=-1).clamp(min=1e-6)
    u = d / length[..., None]
    rel = p - local.start
    along = (rel * u).sum(-1).clamp(min=0.0)
    along = torch.minimum(along, length)
    foot = local.start + u * along[..., None]
    dist = (p - foot).norm(dim=-1)
    lateral = u[..., 0] * rel[..., 1] - u[..., 1] * rel[..., 0]  # left of the lane: positive
    dth = wrap_angle(torch.atan2(u[..., 1], u[..., 0]) - pose[..., 3].reshape(R * N, 1))
    ok = local.valid & (dth.abs() < MAX_HEADING) & (dist < MAX_OFFSET)
    j = torch.where(ok, dist + 0.5 * dth.abs(), torch.full_like(dist, float("inf"))).argmin(-1, keepdim=True)
    found = ok.gather(-1, j)[..., 0]
    e = torch.where(found, lateral.gather(-1, j)[..., 0], torch.zeros_like(dist[..., 0]))
    err = torch.where(found, dth.gather(-1, j)[..., 0], torch.zeros_like(dist[..., 0]))
    return found.reshape(R, N), e.reshape(R, N), err.reshape(R, N)


def steer_to_lane(last_pose: torch.Tensor, action: torch.Tensor, apply: torch.Tensor, segs: EdgeSegments,
                  curvature: torch.Tensor, gain: float, dead_zone: float, dt: float = 0.1,
                  candidates: torch.Tensor | None = None) -> torch.Tensor:
    """The actions [R,N,4] (kinematic: dx, no-slip dy, dz, dheading) with the heading change of every ``apply``
    [R,N] agent more than ``dead_zone`` m off its lane's centre blended towards the pure-pursuit heading change
    back to it (see the module doc); ``curvature`` [R,N]: each agent's curvature bound (1/m); ``candidates``: as
    :func:`lane_offsets`."""
    if gain <= 0 or not bool(apply.any()) or not bool(segs.valid.any()):
        return action
    found, e, dth = lane_offsets(last_pose, segs, candidates)
    dx = action[..., 0]
    look = torch.clamp(dx.abs() / dt * LOOKAHEAD_S, min=MIN_LOOKAHEAD)
    alpha = dth - torch.atan(e / look)  # the pursuit point on the lane, ``look`` m ahead, as seen from the car
    target = 2.0 * torch.sin(alpha) / look * dx  # pure pursuit: the arc through it, over this step's length
    w = gain * ((e.abs() - dead_zone) / max(dead_zone, 1e-6)).clamp(0.0, 1.0)
    w = torch.where(apply & found, w, torch.zeros_like(w))
    dh = action[..., 3] + w * (target - action[..., 3])
    bound = curvature * dx.abs() + STANDSTILL_DH
    dh = torch.maximum(torch.minimum(dh, bound), -bound)
    dh = torch.where(w > 0, dh, action[..., 3])
    dy = torch.where(w > 0, dx * torch.tan(0.5 * dh), action[..., 1])
    return torch.stack([dx, dy, action[..., 2], dh], dim=-1)

