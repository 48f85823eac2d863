"""Routes through the lane graph chosen by an agent's discrete intention, and the path geometry they induce.

A path is one polyline at 0.5 m spacing (concatenated lanes) with the lane spans along it, so the traffic model
can ask "which lane / connector / stop line is ahead at station s" with a lookup instead of a search.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from niva.data.synth import geometry as geo
from niva.data.synth import roadnet as rn

SPACING = geo.LANE_SPACING


@dataclass
class Path:
    xy: np.ndarray  # [P, 2] uniform SPACING
    heading: np.ndarray  # [P]
    speed_cap: np.ndarray  # [P] curvature speed limit (before the agent's comfort scaling), m/s
    spans: list[tuple[float, float, int]] = field(default_factory=list)  # (s_start, s_end, lane id)
    lateral_bias: float = 0.0

    @property
    def length(self) -> float:
        return (len(self.xy) - 1) * SPACING

    def lane_at(self, s: float) -> int:
        for _, s1, lid in self.spans:
            if s < s1:
                return lid
        return self.spans[-1][2]


def follow(net: rn.RoadNetwork, lane: rn.Lane, movement: str | None, rng: np.random.Generator) -> list[int]:
    """Lane ids from ``lane`` to the end of the scene, taking ``movement`` at the (single) junction."""
    seq = [lane.id]
    cur = lane
    for _ in range(10):
        if not cur.exit:
            break
        exits = [net.lanes[e] for e in cur.exit]
        pick = [e for e in exits if e.movement == movement] if movement else []
        if not pick:
            pick = [e for e in exits if e.movement in (None, "straight")] or exits
        cur = pick[int(rng.integers(len(pick)))]
        seq.append(cur.id)
    return seq


def movements_from(net: rn.RoadNetwork, lane: rn.Lane) -> set[str]:
    out = set()
    cur = lane
    for _ in range(4):
        for e in cur.exit:
            mv = net.lanes[e].movement
            if mv:
                out.add(mv)
        if out or not cur.exit:
            break
        cur = net.lanes[cur.exit[0]]
    return out


def build_path(net: rn.RoadNetwork, lane_ids: list[int], lateral_bias: float = 0.0,
               xy_override: dict[int, np.ndarray] | None = None) -> Path:
    pieces, spans = [], []
    for lid in lane_ids:
        xy = (xy_override or {}).get(lid, net.lanes[lid].xy)
        if pieces:
            xy = xy[1:] if np.linalg.norm(xy[0] - pieces[-1][-1]) < 0.3 else xy
        pieces.append(xy)
    raw = np.concatenate(pieces)
    # lane spans measured on the raw polyline, mapped to the resampled arc length
    bounds = np.cumsum([0] + [len(p) for p in pieces])
    xy = geo.resample(raw, SPACING)
    s_all = geo.cumulative_length(raw)
    s0 = 0.0
    for k, lid in enumerate(lane_ids):
        s1 = float(s_all[bounds[k + 1] - 1])
        spans.append((s0, s1, lid))
        s0 = s1
    if lateral_bias:
        xy = geo.offset(xy, lateral_bias)
    h = geo.headings(xy)
    kappa = geo.curvature(xy)
    kappa = np.convolve(kappa, np.ones(5) / 5, mode="same")
    cap = np.sqrt(1.0 / np.maximum(kappa, 1e-4))  # speed at 1 m/s^2 lateral; scaled by sqrt(a_lat) per agent
    return Path(xy=xy, heading=h, speed_cap=cap, spans=spans, lateral_bias=lateral_bias)


def smoothstep(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    return u * u * u * (u * (6 * u - 15) + 10)


def lane_change_path(net: rn.RoadNetwork, path: Path, s_now: float, from_lane: int, to_lane: int,
                     distance: float, rng: np.random.Generator) -> Path:
    """The path that keeps ``path`` up to ``s_now`` and then blends from ``from_lane`` into its neighbour."""
    a = net.lanes[from_lane].xy
    b = net.lanes[to_lane].xy
    pos = path.xy[min(len(path.xy) - 1, int(round(s_now / SPACING)))]
    i0 = int(np.argmin(np.linalg.norm(a - pos, axis=1)))
    n = max(4, int(distance / SPACING))
    u = (np.arange(len(a)) - i0) / n
    w = smoothstep(u)[:, None]
    blend = (1 - w) * a + w * b
    tail = follow(net, net.lanes[to_lane], "straight", rng)[1:]
    pieces = [path.xy[: int(s_now / SPACING) + 1], blend[i0 + 1:]] + [net.lanes[t].xy[1:] for t in tail]
    raw = np.concatenate(pieces)
    xy = geo.resample(raw, SPACING)
    h = geo.headings(xy)
    kappa = np.convolve(geo.curvature(xy), np.ones(5) / 5, mode="same")
    s_blend_end = s_now + (len(a) - 1 - i0) * SPACING
    spans = [sp for sp in path.spans if sp[0] < s_now]
    spans = [(s0, min(s1, s_now), lid) for s0, s1, lid in spans] + [(s_now, s_blend_end, to_lane)]
    s = s_blend_end
    for t in tail:
        ln = geo.cumulative_length(net.lanes[t].xy)[-1]
        spans.append((s, s + ln, t))
        s += ln
    return Path(xy=xy, heading=h, speed_cap=np.sqrt(1.0 / np.maximum(kappa, 1e-4)), spans=spans)
