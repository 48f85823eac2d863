"""The sampler's optional road-keeping rule: a vehicle's step never takes its box further off the road.

Why: in closed loop a small heading error of the learned model compounds into a drift across the road edge (the
eval-val diagnosis: 17.6 % of simulated vehicle steps have no lane running their way, against 1.1 % in the log),
and leaving the road is the one failure a simulator user cannot accept whatever the score. Like the safety gap
(``niva.model.actions.cap_to_gap``) this is a rule on top of the learned model, off by default and measured on its
own (README "Levers"); it is on in the CPU profile, and ``--road-guard false`` gives the model alone.

The rule, per kinematic agent (vehicles, cyclists) and step: the signed distance of the box's most off-road corner
to the road edges (negative = on the road; WOMD road edges have the road on their left, as the official
``distance_to_road_edge``) is computed for the sampled step. Where it exceeds ``max(distance now, 0)``
the step is replaced by the cheapest of a small grid of alternatives (heading change nudged by up to 0.25 rad, then
the step shortened, then standing still) that keeps the box no further off the road than it is; if none does, by
the one that leaves it least far off. With ``pivot`` > 0 the grid also holds the heading unchanged (a step parallel
to the way it points) and every alternative once more with the box turning about a point ``pivot`` x its length
behind its centre (a car's rear axle, about 0.3) instead of about the centre. Why: a box pivoting about its centre
swings its rear corner out by half its length times the turn, so a car touching an edge could neither steer away
from it (rear corner off) nor towards it (front corner off) and stood still there for the rest of the rollout
(tested). Measured: 15 % of the vehicle rollouts that stall where the log drives first stop at a road edge; the
pivot removes a fifth of those and nothing detectable in realism, so it is off by default (README "Levers").
Road edges are the whole map's road-edge polylines where the caller hands
them (``NivaPolicy`` does, :func:`scene_edge_segments`), else the scene's road-edge map tokens (the nearest
``max_map_tokens``); the distance is a 2D check, not the metric: ``niva.wosac.fast.map_features.distance_to_road_edge``
is the exact port of the official feature (z-aware segment choice, the full map), a layer above and 50x the work
per step; here only the side rule at vertices is shared with it.

Centre lines (``lines``, ``SamplerOptions.centre_line_guard``): the solid yellow lines between the two directions
of a road are kept the same way, from whichever side the agent is on (the side of its centre before the step): no
step takes its box further across one, and beyond a line's open end (inside a junction) it does not bind. Why: on
the curves of a two-way road the learned model's lateral drift takes 2.7 % of the vehicle rollouts across a solid
yellow line (``bench/centre_line_where.py``), which no logged vehicle crosses; the oncoming cars then stop face to
face under the safety gap and hold everyone behind them (the stall diagnosis of README "Levers").
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from niva.data.features import MAP_COORD_SCALE, SOLID_YELLOW_LINE_TYPES, NivaBatch, road_edge_token_mask
from niva.model.actions import actions_to_world

# heading nudges (rad) and step scales tried; cost |nudge| / 0.03 + 40 (1 - scale), standing still last: any nudge
# of the grid is cheaper than any shortening (steering along the edge keeps the agent's speed; shortening a step
# also lowers the kinematic speed it carries on with - measured: vehicles 0.1 m/s faster, minADE -0.07 m)
_NUDGES = (0.0, 0.03, -0.03, 0.06, -0.06, 0.12, -0.12, 0.25, -0.25)
_SCALES = (1.0, 0.7, 0.4, 0.0)
# m: margin of the cheap pre-check (which agents are near enough an edge to check their box). Never slack in the
# rule itself: a slack of even 5 cm per step ratchets - each step may go that much further off than the last -
# and measured, it let 17 % of the vehicle rollouts creep off the road by a median 0.17 m.
REACH_MARGIN = 0.05
NEAREST_SEGMENTS = 16  # road-edge segments (~1 m each) kept per agent and step: they cover its box and its step


class EdgeSegments(NamedTuple):
    """Road-edge segments per row, each with its neighbours on the polyline (for the sign at a vertex, as the
    official ``distance_to_road_edge``): start/end [R,S,2], valid [R,S], prev_start / next_end [R,S,2] (the previous
    segment's start, the next one's end; their own start/end are this one's end points), has_prev / has_next [R,S]."""

    start: torch.Tensor
    end: torch.Tensor
    valid: torch.Tensor
    prev_start: torch.Tensor
    next_end: torch.Tensor
    has_prev: torch.Tensor
    has_next: torch.Tensor

    def rows(self, index) -> "EdgeSegments":
        return EdgeSegments(*(x[index] for x in self))

    def repeat_rows(self, r: int) -> "EdgeSegments":
        return EdgeSegments(*(x.repeat_interleave(r, dim=0) for x in self))


def road_edge_segments(batch: NivaBatch, token_mask=road_edge_token_mask) -> EdgeSegments:
    """Road-edge segments of each scene of ``batch`` in the model frame (from its road-edge map tokens; with
    ``token_mask`` = ``niva.data.features.centre_line_token_mask``, its centre-line tokens)."""
    B, M, _ = batch.map_pose.shape
    P = (batch.map_feat.shape[-1] - 1) // 2  # 2P + 1 columns, or 2P + 2 with the speed limits: P either way
    local = batch.map_feat[..., : 2 * P].reshape(B, M, P, 2) * MAP_COORD_SCALE
    c, s = torch.cos(batch.map_pose[..., 2])[..., None], torch.sin(batch.map_pose[..., 2])[..., None]
    px = batch.map_pose[..., 0, None] + c * local[..., 0] - s * local[..., 1]
    py = batch.map_pose[..., 1, None] + s * local[..., 0] + c * local[..., 1]
    pts = torch.stack([px, py], dim=-1)  # [B,M,P,2]
    start, end = pts[:, :, :-1].reshape(B, -1, 2), pts[:, :, 1:].reshape(B, -1, 2)
    edge = token_mask(batch.map_type, batch.map_mask)[:, :, None].expand(B, M, P - 1).reshape(B, -1)
    valid = edge & ((end - start).norm(dim=-1) > 1e-3)  # token padding repeats its last point
    # keep only the road-edge segments (most map tokens are lanes and lines): [B, S_max]
    S = max(int(valid.sum(-1).max()), 1)
    order = torch.argsort((~valid).to(torch.int8), dim=-1, stable=True)[:, :S]
    take = order[..., None].expand(-1, -1, 2)
    start, end, valid = start.gather(1, take), end.gather(1, take), valid.gather(1, order)
    # neighbours on the polyline: the segment that ends where this one starts (and starts where it ends); tokens
    # of one polyline share their end points
    join = (end[:, :, None] - start[:, None]).norm(dim=-1) < 1e-3  # [B,S(j ends),S(i starts)]
    join &= valid[:, :, None] & valid[:, None]
    join &= ~torch.eye(S, dtype=torch.bool, device=join.device)
    has_prev, prev = join.any(1), join.float().argmax(1)  # prev[i]: j with end[j] == start[i]
    has_next, nxt = join.any(2), join.float().argmax(2)  # next[j]: i with start[i] == end[j]
    prev_start = start.gather(1, prev[..., None].expand(-1, -1, 2))
    next_end = end.gather(1, nxt[..., None].expand(-1, -1, 2))
    return EdgeSegments(start, end, valid, prev_start, next_end, has_prev, has_next)


def segments_from_polylines(polylines: list[torch.Tensor]) -> EdgeSegments:
    """One row of :class:`EdgeSegments` from road-edge polylines [L,2] (one frame), each polyline open-ended."""
    start = torch.cat([p[:-1] for p in polylines])[None].float()
    end = torch.cat([p[1:] for p in polylines])[None].float()
    S = start.shape[1]
    first = torch.zeros(S, dtype=torch.bool)
    last = torch.zeros(S, dtype=torch.bool)
    at = 0
    for p in polylines:
        first[at] = True
        at += len(p) - 1
        last[at - 1] = True
    prev = torch.arange(S) - 1
    nxt = torch.arange(S) + 1
    return EdgeSegments(start, end, torch.ones(1, S, dtype=torch.bool), start[:, prev.clamp(min=0)],
                        end[:, nxt.clamp(max=S - 1)], ~first[None], ~last[None])


def guarded_features(m, centre_lines: bool = False) -> np.ndarray:
    """bool [F]: the features of a ``MapPolylines`` the guard keeps boxes from crossing - its road edges, or with
    ``centre_lines`` its solid yellow road lines (``niva.data.features.SOLID_YELLOW_LINE_TYPES``)."""
    from niva.data.scenario import MapType

    if centre_lines:
        return (m.feature_type == MapType.ROAD_LINE) & np.isin(m.feature_subtype, SOLID_YELLOW_LINE_TYPES)
    return m.feature_type == MapType.ROAD_EDGE


def scene_edge_segments(maps, origins: torch.Tensor, centre_lines: bool = False) -> EdgeSegments:
    """The FULL road-edge polylines of each scene's map (``MapPolylines``, world frame) in the model frame (minus
    ``origins`` [B, >=2]), rows padded to the longest; ``centre_lines``: its solid yellow lines instead. Why: the
    model's map tokens are only the nearest ``max_map_tokens`` of a scene (256 in the CPU profile), which can leave
    half of a large scene's road edges out; the policy, which has the whole scenario, hands the sampler these."""
    rows = []
    for m, origin in zip(maps, origins):
        polys = []
        wanted = guarded_features(m, centre_lines)
        for f in range(m.num_features):
            if wanted[f] and m.start[f + 1] - m.start[f] >= 2:
                pts = torch.as_tensor(m.points[m.start[f]: m.start[f + 1], :2], dtype=torch.float64)
                polys.append((pts - origin[:2].double().cpu()).float())
        rows.append(segments_from_polylines(polys) if polys else None)
    return stack_rows(rows, origins.device)


def stack_rows(rows: list[EdgeSegments | None], device) -> EdgeSegments:
    """One-row segment sets (None: a scene without any) padded to the longest and stacked into [B, S, ...]."""
    S = max([1] + [r.start.shape[1] for r in rows if r is not None])

    def pad(r: EdgeSegments | None) -> EdgeSegments:
        if r is None:
            z2, zb = torch.zeros(1, S, 2), torch.zeros(1, S, dtype=torch.bool)
            return EdgeSegments(z2, z2, zb, z2, z2, zb, zb)
        n = S - r.start.shape[1]
        return EdgeSegments(*(torch.nn.functional.pad(x, (0, 0, 0, n) if x.dim() == 3 else (0, n)) for x in r))

    return EdgeSegments(*(torch.cat(xs).to(device) for xs in zip(*(pad(r) for r in rows))))


def box_corners(pose: torch.Tensor, size: torch.Tensor) -> torch.Tensor:
    """Corners [..., 4, 2] of boxes at ``pose`` [..., 4] (x, y, z, heading) of ``size`` [..., >=2] (length, width)."""
    hl, hw = size[..., 0, None] * 0.5, size[..., 1, None] * 0.5
    sx = torch.tensor([1.0, -1.0, -1.0, 1.0], device=pose.device, dtype=pose.dtype)
    sy = torch.tensor([1.0, 1.0, -1.0, -1.0], device=pose.device, dtype=pose.dtype)
    dx, dy = sx * hl, sy * hw
    c, s = torch.cos(pose[..., 3, None]), torch.sin(pose[..., 3, None])
    return torch.stack([pose[..., 0, None] + c * dx - s * dy, pose[..., 1, None] + s * dx + c * dy], dim=-1)


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _projection(points: torch.Tensor, start: torch.Tensor, end: torch.Tensor):
    """points [R,Q,2] against segments [R,S,2] -> (unclamped projection parameter, distance) [R,Q,S]."""
    e = (end - start)[:, None]
    p = points[:, :, None] - start[:, None]
    raw = (p * e).sum(-1) / (e * e).sum(-1).clamp(min=1e-9)
    return raw, (p - raw.clamp(0.0, 1.0)[..., None] * e).norm(dim=-1)


def signed_edge_distance(points: torch.Tensor, segs: EdgeSegments, open_ends: bool = False) -> torch.Tensor:
    """Signed distance of ``points`` [R,Q,2] to the nearest valid segment of their row: positive right of it (off
    the road). At a vertex the side is decided from both segments and the corner's convexity, as the official
    code does. Rows without a segment give -inf (nothing to leave); with ``open_ends`` so do points beyond an
    open end of their nearest polyline (a line, not a boundary: past its end it divides nothing)."""
    raw, d = _projection(points, segs.start, segs.end)
    j = d.masked_fill(~segs.valid[:, None], float("inf")).argmin(-1, keepdim=True)  # [R,Q,1]
    Q = points.shape[1]

    def pick(x: torch.Tensor) -> torch.Tensor:  # [R,S,...] -> the chosen segment's value per point [R,Q,...]
        if x.dim() == 2:
            return x.gather(1, j[..., 0])
        return x.gather(1, j.expand(-1, Q, x.shape[-1]))

    s, e, ps, ne = pick(segs.start), pick(segs.end), pick(segs.prev_start), pick(segs.next_end)
    t, dist = raw.gather(-1, j)[..., 0], d.gather(-1, j)[..., 0]
    n = torch.sign(_cross(points - s, e - s))
    n_prior = torch.sign(_cross(points - ps, s - ps))
    n_next = torch.sign(_cross(points - e, ne - e))
    before = torch.where(_cross(s - ps, e - s) > 0, torch.maximum(n, n_prior), torch.minimum(n, n_prior))
    after = torch.where(_cross(e - s, ne - e) > 0, torch.maximum(n, n_next), torch.minimum(n, n_next))
    sign = torch.where((t < 0) & pick(segs.has_prev), before, torch.where((t > 1) & pick(segs.has_next), after, n))
    out = sign * dist
    keep = segs.valid.any(-1, keepdim=True)
    if open_ends:
        keep = keep & ~(((t < 0) & ~pick(segs.has_prev)) | ((t > 1) & ~pick(segs.has_next)))
    return torch.where(keep, out, torch.full_like(out, float("-inf")))


def _box_offroad(pose: torch.Tensor, size: torch.Tensor, segs: EdgeSegments, side: torch.Tensor | None = None
                 ) -> torch.Tensor:
    """Poses [R,...,4] (sizes [R,...,2]) -> the most off-road corner's signed distance [R,...] (segments per row R).
    ``side`` [R] (centre lines): +1 / -1 for an agent left / right of its line, 0 for none; the distance is then
    how far the corner lies across the line from that side, and beyond a line's open ends nothing binds."""
    corners = box_corners(pose, size)  # [R,...,4,2]
    R = corners.shape[0]
    d = signed_edge_distance(corners.reshape(R, -1, 2), segs, open_ends=side is not None)
    if side is not None:
        d = torch.where(torch.isfinite(d), d * side[:, None], d)
    return d.reshape(corners.shape[:-1]).amax(-1)


def nearest_segment_index(points: torch.Tensor, segs: EdgeSegments, k: int) -> torch.Tensor:
    """Indices [R,Q,k] of the ``k`` valid segments of its row nearest each point [R,Q,2] (unsigned distance)."""
    _, d = _projection(points, segs.start, segs.end)
    d = d.masked_fill(~segs.valid[:, None], float("inf"))
    return d.topk(min(k, d.shape[-1]), dim=-1, largest=False).indices


def take_segments(segs: EdgeSegments, idx: torch.Tensor) -> EdgeSegments:
    """The segments ``idx`` [R,Q,k] of each row, as rows [R*Q, k, ...] (one per point)."""
    rows = torch.arange(idx.shape[0], device=idx.device)[:, None, None]
    return EdgeSegments(*(x[rows, idx].flatten(0, 1) for x in segs))


def nearest_segments(points: torch.Tensor, segs: EdgeSegments, k: int) -> EdgeSegments:
    """The ``k`` segments nearest each point [R,Q,2] (unsigned distance), as rows [R*Q, k, ...]."""
    return take_segments(segs, nearest_segment_index(points, segs, k))


def _with_step(action: torch.Tensor, dh: torch.Tensor, scale: torch.Tensor,
               pivot: torch.Tensor | float = 0.0) -> torch.Tensor:
    """Actions [...,4] with heading change ``dh`` and the longitudinal step scaled (no-slip ``dy`` recomputed);
    ``pivot`` (m behind the centre, broadcast): the box turns about that point, which moves its centre sideways by
    ``pivot sin(dh)`` (and back by ``pivot (1 - cos dh)``)."""
    dx = action[..., 0] * scale
    dx, dh = torch.broadcast_tensors(dx, dh)
    dy = dx * torch.tan(0.5 * dh) + pivot * torch.sin(dh)
    dx = dx - pivot * (1.0 - torch.cos(dh))
    return torch.stack([dx, dy, action[..., 2].expand_as(dx), dh], dim=-1)


def keep_on_road(last_pose: torch.Tensor, action: torch.Tensor, size: torch.Tensor, apply: torch.Tensor,
                 segs, pivot: float = 0.0, lines: EdgeSegments | None = None) -> torch.Tensor:
    """The actions [R,N,4] with every ``apply`` [R,N] agent's step that would take its box further off the road
    replaced by the cheapest alternative that does not (see the module doc). ``segs``: :func:`road_edge_segments`
    rows matching ``last_pose`` [R,N,4] (None: no road edges). ``pivot``: where the alternatives may turn the box
    about, as a fraction of its length behind the centre (0 = the centre only, as before). ``lines``: centre-line
    segments of the same rows, kept from the side each agent is on (None: none).

    Cost: one centre-to-edge distance per agent; the box corners are only checked for agents whose centre is within
    reach of an edge this step (half the box diagonal + the step + ``REACH_MARGIN``)."""
    kinds = [(g, sided) for g, sided in ((segs, False), (lines, True)) if g is not None and bool(g.valid.any())]
    if not bool(apply.any()) or not kinds:
        return action
    size = size[..., :2]
    R, N = apply.shape
    reach = 0.5 * size.norm(dim=-1) + action[..., :2].norm(dim=-1) + REACH_MARGIN
    near = torch.zeros_like(apply)
    found = []
    for g, sided in kinds:
        local = nearest_segments(last_pose[..., :2], g, NEAREST_SEGMENTS)  # rows R*N
        centre = signed_edge_distance(last_pose[..., :2].reshape(-1, 1, 2), local, open_ends=sided).reshape(R, N)
        near |= apply & (centre.abs() <= reach)
        found.append((local, centre, sided))
    if not bool(near.any()):
        return action
    r, n = near.nonzero(as_tuple=True)
    a, lp, sz = action[r, n], last_pose[r, n], size[r, n]  # [F,4], [F,4], [F,2]
    both = torch.stack([lp, actions_to_world(lp, a)], dim=1)  # [F,2,4]
    checks = []  # per kind: each checked agent's nearest segments [F,k,...], its side (lines) and what it may reach
    excess = torch.full_like(both[:, 0, 0], float("-inf"))  # how much further off than allowed the step goes [F]
    for local, centre, sided in found:
        rows = local.rows(r * N + n)
        c = centre[r, n]
        side = torch.where(torch.isfinite(c), -torch.sign(c), torch.zeros_like(c)) if sided else None
        d = _box_offroad(both, sz[:, None].expand(-1, 2, -1), rows, side)  # [F,2]
        allowed = d[:, 0].clamp(min=0.0)  # on the road (on its side): stay there; off it: no further off
        checks.append((rows, side, allowed))
        excess = torch.maximum(excess, d[:, 1] - allowed)
    bad = excess > 0
    if not bool(bad.any()):
        return action
    f = bad.nonzero(as_tuple=True)[0]
    nudges = torch.tensor(_NUDGES, device=action.device, dtype=action.dtype)
    scales = torch.tensor(_SCALES, device=action.device, dtype=action.dtype)
    nud, sca = (g.reshape(-1) for g in torch.meshgrid(nudges, scales, indexing="ij"))  # [C]
    F = len(f)

    def price(turn: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:  # the grid's cost of a nudge and a scale
        return turn.abs() / 0.03 + (1.0 - scale) * 40.0

    dh = a[f][:, None, 3] + nud  # [F',C]
    sca = sca.expand(F, -1)
    cost = price(nud, sca)
    arm = torch.zeros_like(dh)  # m behind the centre the box turns about
    if pivot > 0:  # + the heading held; + every alternative once more turning about the pivot (a little dearer)
        dh = torch.cat([dh, dh.new_zeros(F, len(_SCALES))], dim=1)
        sca = torch.cat([sca, scales.expand(F, -1)], dim=1)
        cost = torch.cat([cost, price(a[f][:, None, 3], scales)], dim=1)  # holding it = nudging by -dh
        turn = (pivot * sz[f][:, 0])[:, None].expand_as(dh)
        dh, sca, cost = torch.cat([dh, dh], 1), torch.cat([sca, sca], 1), torch.cat([cost, cost + 0.5], 1)
        arm = torch.cat([torch.zeros_like(turn), turn], dim=1)
    still = dh.new_zeros(F, 1)
    dh, sca, arm = torch.cat([dh, still], 1), torch.cat([sca, still], 1), torch.cat([arm, still], 1)  # + standing
    cost = torch.cat([cost, cost.new_full((F, 1), 100.0)], dim=1)
    cand = _with_step(a[f][:, None], dh, sca, arm)  # [F',C+1,4]
    cand_pose = actions_to_world(lp[f][:, None], cand)
    ok = torch.ones_like(cost, dtype=torch.bool)  # [F',C+1]: no kind's box further off than it allows
    far = torch.full_like(cost, float("-inf"))  # the furthest off of the kinds
    for rows, side, allowed in checks:
        dc = _box_offroad(cand_pose, sz[f][:, None].expand(-1, cand.shape[1], -1), rows.rows(f),
                          None if side is None else side[f])
        ok &= dc <= allowed[f][:, None]
        far = torch.maximum(far, dc)
    score = torch.where(ok, cost, 1e6 + far)  # allowed: cheapest; none: least far off
    best = score.argmin(-1)
    out = action.clone()
    out[r[f], n[f]] = cand[torch.arange(len(f), device=action.device), best]
    return out
