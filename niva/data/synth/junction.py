"""Junction templates: a signalised 4-way intersection and a stop-controlled T-junction.

A junction is a set of straight arms around a centre. Each arm carries incoming lanes (left of its outward
direction) and outgoing lanes (right of it); kerbs are filleted between neighbouring arms, crosswalks sit just inside
the stop lines, and connectors (interpolating lanes) join every incoming lane to the exits of its movements.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from niva.data.synth import geometry as geo
from niva.data.synth import roadnet as rn
from niva.data.synth.signals import build_signal_program


@dataclass
class Arm:
    index: int
    angle: float
    n_in: int
    n_out: int
    length: float
    r0: float = 0.0  # where the kerb fillets end along the arm
    r_stop: float = 0.0

    @property
    def d(self) -> np.ndarray:
        return np.array([np.cos(self.angle), np.sin(self.angle)])

    @property
    def n(self) -> np.ndarray:
        return np.array([-np.sin(self.angle), np.cos(self.angle)])

    def point(self, r: float, lateral: float) -> np.ndarray:
        return self.d * r + self.n * lateral


def _movement(from_arm: Arm, to_arm: Arm) -> str:
    rel = geo.wrap_angle(to_arm.angle - (from_arm.angle + np.pi))
    if abs(rel) < np.radians(40):
        return "straight"
    return "left" if rel > 0 else "right"


def _line_intersection(p, u, q, v) -> tuple[float, float] | None:
    """Parameters (t, s) with p + t u = q + s v, or None when parallel."""
    m = np.array([u, -v]).T
    if abs(np.linalg.det(m)) < 1e-6:
        return None
    t, s = np.linalg.solve(m, q - p)
    return float(t), float(s)


def _corner(a: Arm, b: Arm, width: float, fillet: float):
    """Kerb between arm ``a`` and the next arm ``b`` counter-clockwise: tangent points (along each arm) and arc."""
    wa = a.n_in * width
    wb = b.n_out * width
    gap = (b.angle - a.angle) % (2 * np.pi)
    pa = a.n * wa
    pb = -b.n * wb
    if gap > np.radians(150):  # nearly straight through (the open side of a T): join the two lines directly
        return 3.0, 3.0, None, None
    hit = _line_intersection(pa, a.d, pb, b.d)
    t, s = hit
    tan_half = np.tan(gap / 2)
    ta = t + fillet / tan_half
    tb = s + fillet / tan_half
    p = pa + a.d * t
    bis = (a.d + b.d) / np.linalg.norm(a.d + b.d)
    c = p + bis * fillet / np.sin(gap / 2)
    a_pt = pa + a.d * ta
    b_pt = pb + b.d * tb
    a0 = np.arctan2(*(a_pt - c)[::-1])
    a1 = np.arctan2(*(b_pt - c)[::-1])
    delta = geo.wrap_angle(a1 - a0)
    u = np.linspace(0, 1, max(4, int(abs(delta) * fillet / geo.EDGE_SPACING) + 2))
    arc = c + fillet * np.stack([np.cos(a0 + delta * u), np.sin(a0 + delta * u)], axis=1)
    return ta, tb, arc, (c, a0, delta)


def _kerb_parallel_turn(p0, p1, circle, radius: float) -> np.ndarray:
    """A right turn that keeps the kerb's distance: straight, an arc concentric with the fillet, straight.

    The corners of the transitions are softened by a short moving average (curvature would otherwise jump).
    """
    c, a0, delta = circle
    u = np.linspace(0, 1, max(6, int(abs(delta) * radius / 0.25)))
    arc = c + radius * np.stack([np.cos(a0 + delta * u), np.sin(a0 + delta * u)], axis=1)
    raw = np.concatenate([geo.line(p0, arc[0], 0.25), arc[1:], geo.line(arc[-1], p1, 0.25)[1:]])
    xy = geo.resample(raw, 0.25)
    k = 9
    pad = np.concatenate([np.repeat(xy[:1], k, 0), xy, np.repeat(xy[-1:], k, 0)])
    kernel = np.ones(2 * k + 1) / (2 * k + 1)
    sm = np.stack([np.convolve(pad[:, d], kernel, mode="valid") for d in range(2)], axis=1)
    sm[0], sm[-1] = p0, p1
    return geo.resample(sm, geo.LANE_SPACING)


def _best_connector(net: rn.RoadNetwork, p0, h0, p1, h1, movement: str) -> np.ndarray:
    """The Hermite connector (over a few tangent lengths) that keeps most clearance from the kerbs.

    Right turns hug the kerb fillet; a wide vehicle must keep its corners on the road for the official offroad
    feature, so the shape is chosen numerically rather than by a fixed tangent length.
    """
    if movement == "straight":
        return geo.hermite(p0, h0, p1, h1, tangent_scale=1.0)
    best, best_c = None, -np.inf
    for scale in (0.9, 1.05, 1.2, 1.4, 1.6):
        xy = geo.hermite(p0, h0, p1, h1, tangent_scale=scale)
        c = net.edge_clearance(xy)
        if c > best_c + 0.05:
            best, best_c = xy, c
    return best


def build_junction(rng: np.random.Generator, kind: str, small: bool = False, scale: float = 1.0) -> rn.RoadNetwork:
    """``kind``: "four_way" (signalised) or "t_junction" (stop signs on the minor arm). ``scale`` multiplies the arm
    lengths (the WOMD-sized profile; 1.0 draws exactly the default maps)."""
    net = rn.RoadNetwork(template=kind)
    width = float(rng.uniform(3.3, 3.9))
    fillet = float(rng.uniform(6.0, 12.0))
    speed = float(rng.choice([13.4, 15.6]))  # 30 / 35 mph
    base = float(rng.uniform(-0.2, 0.2))
    if kind == "four_way":
        angles = [base + k * np.pi / 2 + rng.uniform(-0.2, 0.2) for k in range(4)]
        lanes_axis = [int(rng.choice([1, 2, 2, 3])), int(rng.choice([1, 1, 2, 2, 3]))]
        if small:
            lanes_axis = [1, 1]
        counts = [lanes_axis[k % 2] for k in range(4)]
    else:
        stem = base + np.pi / 2 * rng.choice([1, -1]) + rng.uniform(-0.3, 0.3)
        angles = [base, base + np.pi + rng.uniform(-0.06, 0.06), stem]
        main = 1 if small else int(rng.choice([1, 1, 2]))
        counts = [main, main, 1 if small else int(rng.choice([1, 1, 2]))]
    order = np.argsort(np.mod(angles, 2 * np.pi))
    arm_len = (lambda: float(rng.uniform(35, 45))) if small else (lambda: float(rng.uniform(50, 80)))
    if scale != 1.0:
        drawn = arm_len
        arm_len = lambda: drawn() * scale  # noqa: E731 - the same draws, longer arms
    arms = [Arm(i, float(np.mod(angles[k], 2 * np.pi)), counts[k], counts[k], arm_len()) for i, k in enumerate(order)]
    is_stem = [kind == "t_junction" and order[i] == 2 for i in range(len(arms))]
    na = len(arms)

    # kerbs
    corners = []
    reach = np.full(na, 3.0)
    for i in range(na):
        a, b = arms[i], arms[(i + 1) % na]
        ta, tb, arc, circle = _corner(a, b, width, fillet)
        corners.append((ta, tb, arc, circle))
        reach[i] = max(reach[i], ta)
        reach[(i + 1) % na] = max(reach[(i + 1) % na], tb)
    cw_width = float(rng.uniform(3.0, 4.5))
    for i, arm in enumerate(arms):
        arm.r0 = float(reach[i]) + 0.5
        arm.r_stop = arm.r0 + cw_width + 1.0
    for i in range(na):
        a, b = arms[i], arms[(i + 1) % na]
        ta, tb, arc, _circle = corners[i]
        wa, wb = a.n_in * width, b.n_out * width
        far_a = a.point(a.r_stop + a.length, wa)
        far_b = b.point(b.r_stop + b.length, wb * -1)
        if arc is None:
            pts = [far_a, a.point(ta, wa), b.point(tb, -wb), far_b]
            net.add_edge(np.concatenate([geo.line(pts[0], pts[1], 1.0), geo.line(pts[1], pts[2], 1.0)[1:],
                                         geo.line(pts[2], pts[3], 1.0)[1:]]))
            walk = geo.offset(np.stack(pts), -2.5)
        else:
            pts = np.concatenate([geo.line(far_a, a.point(ta, wa), 1.0), arc[1:-1],
                                  geo.line(b.point(tb, -wb), far_b, 1.0)])
            net.add_edge(pts)
            walk = geo.offset(geo.resample(pts, 1.0), -2.5)
        net.ped_paths.append(geo.resample(walk, 0.5))

    # lanes, lines, crosswalks
    incoming: dict[int, list[rn.Lane]] = {}
    outgoing: dict[int, list[rn.Lane]] = {}
    for i, arm in enumerate(arms):
        r_far = arm.r_stop + arm.length
        ref = geo.line(arm.point(arm.r_stop, 0), arm.point(r_far, 0), geo.LANE_SPACING)
        ins, outs = [], []
        for j in range(arm.n_in):
            xy = geo.offset(ref, (j + 0.5) * width)[::-1]
            ins.append(net.add_lane(xy, speed, approach=i))
        for j in range(arm.n_out):
            outs.append(net.add_lane(geo.offset(ref, -(j + 0.5) * width), speed, approach=i))
        for j in range(arm.n_in - 1):
            net.set_neighbours(ins[j], ins[j + 1])
            fid = net.add_line(rn.LINE_BROKEN_WHITE, geo.offset(ref, (j + 1) * width))
            ins[j].right_line = ins[j + 1].left_line = fid
        for j in range(arm.n_out - 1):
            net.set_neighbours(outs[j], outs[j + 1])
            fid = net.add_line(rn.LINE_BROKEN_WHITE, geo.offset(ref, -(j + 1) * width))
            outs[j].right_line = outs[j + 1].left_line = fid
        centre_kind = rn.LINE_SOLID_DOUBLE_YELLOW if rng.random() < 0.8 else rn.LINE_BROKEN_YELLOW
        fid = net.add_line(centre_kind, ref)
        ins[0].left_line = outs[0].left_line = fid
        incoming[i], outgoing[i] = ins, outs
        r_mid = arm.r0 + 0.5 + cw_width / 2
        wl, wr = arm.n_in * width, arm.n_out * width
        centre = arm.point(r_mid, (wl - wr) / 2)
        net.crosswalks.append((net.new_id(), geo.rectangle(centre, arm.angle + np.pi / 2, wl + wr + 1.0, cw_width)))
        # a pedestrian crossing this arm on its crosswalk, from the right sidewalk to the left one
        lead = float(rng.uniform(6, 14))
        cross = np.stack([arm.point(r_mid + lead, -wr - 2.5), arm.point(r_mid, -wr - 2.5),
                          arm.point(r_mid, wl + 2.5), arm.point(r_mid + lead + 4, wl + 2.5)])
        net.ped_crossings.append((geo.resample(cross, 0.5), net.crosswalks[-1][0]))

    # connectors
    signalised = kind == "four_way"
    for i, arm in enumerate(arms):
        ins = incoming[i]
        moves = {}
        for k, other in enumerate(arms):
            if k != i:
                moves.setdefault(_movement(arm, other), k)
        n = len(ins)
        lane_moves: list[list[str]] = [[] for _ in range(n)]
        if n == 1:
            lane_moves[0] = list(moves)
        else:
            if "left" in moves:
                lane_moves[0].append("left")
            for j in range(1 if "left" in moves else 0, n):
                if "straight" in moves:
                    lane_moves[j].append("straight")
            if "right" in moves:
                lane_moves[n - 1].append("right")
            for j in range(n):
                if not lane_moves[j]:
                    lane_moves[j].append("right" if "right" in moves else "left")
        dedicated_left = n > 1 and lane_moves[0] == ["left"]
        for j, lane in enumerate(ins):
            for mv in lane_moves[j]:
                k = moves[mv]
                outs = outgoing[k]
                if mv == "left":
                    target = outs[0]
                elif mv == "right":
                    target = outs[-1]
                else:
                    through = [jj for jj in range(n) if "straight" in lane_moves[jj]]
                    pos = through.index(j)
                    shift = len(outs) - len(through)
                    target = outs[min(len(outs) - 1, max(0, pos + shift))]
                p0, p1 = lane.xy[-1], target.xy[0]
                h0 = np.arctan2(*(lane.xy[-1] - lane.xy[-2])[::-1])
                h1 = np.arctan2(*(target.xy[1] - target.xy[0])[::-1])
                circle = corners[i][3] if mv == "right" else None
                if circle is not None and lane is ins[-1] and target is outs[-1]:
                    xy = _kerb_parallel_turn(p0, p1, circle, fillet + width / 2)
                else:
                    xy = _best_connector(net, p0, h0, p1, h1, mv)
                if signalised:
                    control, prio = "signal", rn.PRIORITY_MAJOR if mv != "left" else rn.PRIORITY_PERMISSIVE
                elif is_stem[i]:
                    control, prio = "stop", rn.PRIORITY_STOP_CONTROLLED
                else:
                    control, prio = None, rn.PRIORITY_MAJOR if mv != "left" else rn.PRIORITY_PERMISSIVE
                conn = net.add_lane(xy, speed, connector=True, movement=mv,
                                    control=control, priority=prio, approach=i)
                conn.dedicated_left = dedicated_left and mv == "left"  # type: ignore[attr-defined]
                net.link(lane, conn)
                net.link(conn, target)
                if control == "signal":
                    net.signal_lanes.append(conn.id)
        if is_stem[i]:
            pos = arm.point(arm.r_stop + 0.5, arm.n_in * width + 0.8)  # kerb side of the approach
            net.stop_signs.append((net.new_id(), [ln.id for ln in ins], pos))
    net.compute_conflicts()
    if signalised:
        net.signals = build_signal_program(rng, net, arms)
    net.params = {"lane_width": width, "fillet": fillet, "speed_limit": speed, "arms": len(arms),
                  "lanes_per_arm": [a.n_in for a in arms], "crosswalk_width": cw_width}
    # occasional driveway beside an arm
    if rng.random() < 0.3:
        arm = arms[int(rng.integers(na))]
        r = arm.r_stop + float(rng.uniform(15, arm.length - 10))
        c = arm.point(r, -arm.n_out * width - 3.0)
        net.driveways.append((net.new_id(), geo.rectangle(c, arm.angle, 5.0, 6.0)))
    return net
