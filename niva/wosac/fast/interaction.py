"""Distance to the nearest object (rounded boxes), and time to collision - ports of ``interaction_features``.

Speed: the exact box-to-box signed distance (Minkowski difference, as the official code) is computed only for
candidate pairs that can be the nearest one. Both rounded boxes contain their centres, so the true distance is at
most the centre distance; and it is at least the centre distance minus both circumradii. A pair whose lower bound
exceeds the smallest centre distance of that evaluated box can never be the minimum, so it is skipped (exact).
"""

from __future__ import annotations

import math

import torch

EXTREMELY_LARGE_DISTANCE = 1e10
CORNER_ROUNDING_FACTOR = 0.7
MAX_HEADING_DIFF = math.radians(75.0)
MAX_HEADING_DIFF_FOR_SMALL_OVERLAP = math.radians(10.0)
SMALL_OVERLAP_THRESHOLD = 0.5
MAXIMUM_TIME_TO_COLLISION = 5.0

_ORDER_1 = torch.tensor([0, 0, 1, 1, 2, 2, 3, 3])
_ORDER_2 = torch.tensor([0, 1, 1, 2, 2, 3, 3, 0])
_CORNER_SIGNS = torch.tensor([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])


def box_corners_2d(x, y, length, width, heading) -> torch.Tensor:
    """Bottom corners, counter-clockwise like ``box_utils.get_upright_3d_box_corners``: [..., 4, 2]."""
    signs = _CORNER_SIGNS.to(x.device)
    dx = signs[:, 0] * (length * 0.5)[..., None]
    dy = signs[:, 1] * (width * 0.5)[..., None]
    c, s = torch.cos(heading)[..., None], torch.sin(heading)[..., None]
    return torch.stack([c * dx - s * dy + x[..., None], s * dx + c * dy + y[..., None]], dim=-1)


def _downmost_edge(x: torch.Tensor, y: torch.Tensor):
    """Index of the lowest corner (first on ties, as tf.argmin) and the unit direction of the edge it starts."""
    idx = torch.zeros_like(y[:1], dtype=torch.int64)
    low = y[:1]
    for k in range(1, 4):  # an unrolled argmin over 4 rows: strict '<' keeps the first minimum
        better = y[k : k + 1] < low
        idx = torch.where(better, k, idx)
        low = torch.where(better, y[k : k + 1], low)
    nxt = (idx + 1) & 3
    dx = torch.gather(x, 0, nxt) - torch.gather(x, 0, idx)
    dy = torch.gather(y, 0, nxt) - torch.gather(y, 0, idx)
    norm = torch.sqrt(dx * dx + dy * dy)
    return idx, dx / norm, dy / norm


def minkowski_sum(x1, y1, x2, y2):
    """``geometry_utils.minkowski_sum_of_box_and_box_points`` for CCW boxes given as corner rows [4, M] ->
    octagon rows [8, M] (components first, pairs innermost: long contiguous rows for every op)."""
    i1, d1x, d1y = _downmost_edge(x1, y1)
    i2, d2x, d2y = _downmost_edge(x2, y2)
    cond = (d1x * d2y - d1y * d2x) >= 0.0  # [1, M]
    o1, o2 = _ORDER_1.to(x1.device)[:, None], _ORDER_2.to(x1.device)[:, None]
    ord1 = (torch.where(cond, o2, o1) + i1) & 3  # [8, M]
    ord2 = (torch.where(cond, o1, o2) + i2) & 3
    return (torch.gather(x1, 0, ord1) + torch.gather(x2, 0, ord2),
            torch.gather(y1, 0, ord1) + torch.gather(y2, 0, ord2))


def signed_distance_origin_to_polygon(px: torch.Tensor, py: torch.Tensor) -> torch.Tensor:
    """``signed_distance_from_point_to_convex_polygon`` with the query point at the origin; vertex rows [P, M]."""
    ex = torch.roll(px, -1, dims=0) - px
    ey = torch.roll(py, -1, dims=0) - py
    length = torch.sqrt(ex * ex + ey * ey)
    tx, ty = ex / length, ey / length
    nx, ny = -ty, tx
    vx, vy = -px, -py
    vertex_d = torch.sqrt(vx * vx + vy * vy)
    perp = -nx * vx + -ny * vy
    inside = torch.all(perp <= 0, dim=0)
    proj = (tx * vx + ty * vy) / length
    on_edge = (proj >= 0.0) & (proj <= 1.0)
    edge_d = torch.where(on_edge, perp.abs(), torch.full_like(perp, math.inf))
    d = torch.minimum(edge_d.amin(dim=0), vertex_d.amin(dim=0))
    return torch.where(inside, -d, d)


def _rounded_core(x, y, length, width, heading):
    shrink = torch.minimum(length, width) * CORNER_ROUNDING_FACTOR / 2.0
    corners = box_corners_2d(x, y, length - 2.0 * shrink, width - 2.0 * shrink, heading)
    return corners, shrink


def distance_to_nearest_object(x, y, length, width, heading, valid, n_eval: int,
                               row_mask: torch.Tensor | None = None, pair_chunk: int = 1 << 18) -> torch.Tensor:
    """Signed distance from each evaluated box to its nearest valid other box.

    Inputs [B, N, T] (objects ordered evaluated first); returns [B, E, T] with E = ``n_eval``. Only the candidate
    pairs (see the module docstring) are evaluated exactly, as a ragged list. ``row_mask`` [B, E]: evaluated rows
    to compute (others are left at 1e10).
    """
    corners, shrink = _rounded_core(x, y, length, width, heading)  # [B,N,T,4,2], [B,N,T]
    b, n, t = x.shape
    e = n_eval
    dx, dy = x[:, :e, None] - x[:, None], y[:, :e, None] - y[:, None]
    centre = dx.mul_(dx).addcmul_(dy, dy).sqrt_()  # [B, E, N, T] (bounds only: any rounding is in the margin)
    radius = 0.5 * torch.sqrt(length * length + width * width)
    lower = centre - radius[:, :e, None] - radius[:, None]
    ok = valid[:, :e, None] & valid[:, None]
    ok &= ~torch.eye(e, n, dtype=torch.bool, device=x.device)[None, :, :, None]
    if row_mask is not None:
        ok &= row_mask[:, :, None, None]
    upper = torch.where(ok, centre, torch.full_like(centre, math.inf)).amin(dim=2, keepdim=True)
    # The margin is far above float32 rounding at WOMD-sized coordinates (1e4 m).
    keep = ok & (lower <= upper * (1 + 1e-5) + 1e-2)
    bi, ei, oi, ti = keep.nonzero(as_tuple=True)
    out = torch.full((b * e * t,), EXTREMELY_LARGE_DISTANCE, dtype=x.dtype, device=x.device)
    for c0 in range(0, bi.numel(), pair_chunk):
        sl = slice(c0, c0 + pair_chunk)
        pb, pe, po, pt = bi[sl], ei[sl], oi[sl], ti[sl]
        c1 = corners[pb, pe, pt].permute(1, 2, 0)  # [4, 2, M]
        c2 = -corners[pb, po, pt].permute(1, 2, 0)
        sd = signed_distance_origin_to_polygon(*minkowski_sum(c1[:, 0], c1[:, 1], c2[:, 0], c2[:, 1]))
        sd = sd - shrink[pb, pe, pt] - shrink[pb, po, pt]
        out.scatter_reduce_(0, (pb * e + pe) * t + pt, sd, reduce="amin")
    return out.reshape(b, e, t)


def time_to_collision(x, y, length, width, heading, valid, n_eval: int, speed: torch.Tensor,
                      chunk: int = 64) -> torch.Tensor:
    """Time to collision with the box ahead, [B, N, T] inputs -> [B, E, T] (port of the official function).

    ``speed`` is the 2D central-difference speed [B, N, T] (NaN at both ends).
    """
    b, n, t = x.shape
    e = n_eval
    out = torch.empty((b, e, t), dtype=x.dtype, device=x.device)
    for b0 in range(0, b, chunk):
        sl = slice(b0, b0 + chunk)
        ex, ey, el, ew, eh, es = (v[sl, :e, None] for v in (x, y, length, width, heading, speed))  # [b,E,1,T]
        ox, oy, ol, ow, oh, os_ = (v[sl, None] for v in (x, y, length, width, heading, speed))  # [b,1,N,T]
        yaw_diff = torch.abs(oh - eh)
        c, s = torch.cos(yaw_diff), torch.sin(yaw_diff)
        long_off = ol / 2.0 * c.abs() + ow / 2.0 * s.abs()
        lat_off = ol / 2.0 * s.abs() + ow / 2.0 * c.abs()
        dx, dy = ox - ex, oy - ey
        rc, rs = torch.cos(-eh), torch.sin(-eh)
        rel_x = rc * dx - rs * dy
        rel_y = rs * dx + rc * dy
        long_d = rel_x - el / 2.0 - long_off
        lat_overlap = torch.abs(rel_y) - ew / 2.0 - lat_off
        following = (long_d > 0.0) & (yaw_diff <= MAX_HEADING_DIFF) & (lat_overlap < 0.0)
        following = following & ((lat_overlap < -SMALL_OVERLAP_THRESHOLD)
                                 | (yaw_diff <= MAX_HEADING_DIFF_FOR_SMALL_OVERLAP))
        ok = valid[sl, None] & following
        masked = long_d + (1.0 - ok.to(x.dtype)) * EXTREMELY_LARGE_DISTANCE
        idx = torch.argmin(masked, dim=2, keepdim=True)
        dist = torch.gather(masked, 2, idx)[:, :, 0]
        ahead_speed = torch.gather(os_.expand_as(masked), 2, idx)[:, :, 0]
        rel_speed = es[:, :, 0] - ahead_speed
        ttc = torch.where(rel_speed > 0.0, torch.clamp(dist / rel_speed, max=MAXIMUM_TIME_TO_COLLISION),
                          torch.full_like(dist, MAXIMUM_TIME_TO_COLLISION))
        out[sl] = ttc
    return out
