"""Corridor templates: a multi-lane straight or curved road (lane changes), and an on-ramp merge.

Lanes of one section are offsets of one reference line with the same number of points, so neighbouring lanes
correspond point by point; a lane change is a blend between the two (see ``routes.lane_change_path``).
"""

from __future__ import annotations

import numpy as np

from niva.data.synth import geometry as geo
from niva.data.synth import roadnet as rn


def _reference(rng: np.random.Generator, length: float, curved: bool) -> np.ndarray:
    """A reference line at 0.5 m spacing: straight, one arc, or an S made of two arcs."""
    n = int(length / geo.LANE_SPACING) + 1
    s = np.linspace(0, length, n)
    if not curved:
        k = np.zeros(n)
    else:
        k1 = rng.uniform(1 / 220, 1 / 110) * rng.choice([-1, 1])
        k2 = rng.uniform(-1 / 200, 1 / 200) if rng.random() < 0.5 else -k1
        split = rng.uniform(0.35, 0.65) * length
        k = np.where(s < split, k1, k2)
        # ease in / out so heading rate stays continuous at the ends
        ramp = np.clip(np.minimum(s, length - s) / 20.0, 0, 1)
        k = k * ramp
    h = np.concatenate([[0.0], np.cumsum(k[:-1] * np.diff(s))])
    ds = np.diff(s, prepend=0.0)
    xy = np.stack([np.cumsum(np.cos(h) * ds), np.cumsum(np.sin(h) * ds)], axis=1)
    return xy - xy[len(xy) // 2]


def _section(net: rn.RoadNetwork, ref: np.ndarray, n_f: int, n_b: int, width: float, speed: float,
             lines: bool = True) -> tuple[list[rn.Lane], list[rn.Lane]]:
    """Forward lanes right of ``ref`` (index 0 = leftmost) and backward lanes left of it."""
    fwd = [net.add_lane(geo.offset(ref, -(j + 0.5) * width), speed) for j in range(n_f)]
    bwd = [net.add_lane(geo.offset(ref, (j + 0.5) * width)[::-1], speed) for j in range(n_b)]
    for group, sign in ((fwd, -1), (bwd, 1)):
        for j in range(len(group) - 1):
            net.set_neighbours(group[j], group[j + 1])
            if lines:
                fid = net.add_line(rn.LINE_BROKEN_WHITE, geo.offset(ref, sign * (j + 1) * width))
                group[j].right_line = group[j + 1].left_line = fid
    return fwd, bwd


def build_multilane(rng: np.random.Generator, small: bool = False, scale: float = 1.0) -> rn.RoadNetwork:
    net = rn.RoadNetwork(template="multilane")
    width = float(rng.uniform(3.3, 3.9))
    length = float(rng.uniform(90, 110) if small else rng.uniform(170, 230))
    if scale != 1.0:
        length *= scale
    curved = rng.random() < 0.6
    speed = float(rng.choice([15.6, 17.9]))  # 35 / 40 mph
    n_f = 2 if small else int(rng.choice([2, 2, 3]))
    n_b = 1 if small else int(rng.choice([0, 1, 2, 2]))
    ref = _reference(rng, length, curved)
    fwd, bwd = _section(net, ref, n_f, n_b, width, speed)
    if n_b:
        kind = rn.LINE_SOLID_DOUBLE_YELLOW if rng.random() < 0.7 else rn.LINE_PASSING_DOUBLE_YELLOW
        fid = net.add_line(kind, ref)
        fwd[0].left_line = bwd[0].left_line = fid
    net.add_edge(geo.offset(ref, -n_f * width))  # traversed forward: road on the left
    net.add_edge(geo.offset(ref, max(n_b, 0) * width)[::-1] if n_b else ref[::-1] + 0.0)
    # sidewalks just outside both edges
    net.ped_paths.append(geo.offset(ref, -n_f * width - 2.5))
    net.ped_paths.append(geo.offset(ref, n_b * width + 2.5)[::-1])
    i_mid = int(rng.uniform(0.3, 0.7) * len(ref))
    h = geo.headings(ref)
    if rng.random() < 0.5:  # a mid-block crosswalk
        c = ref[i_mid] + np.array([-np.sin(h[i_mid]), np.cos(h[i_mid])]) * (n_b - n_f) * width / 2
        cw = geo.rectangle(c, h[i_mid] + np.pi / 2, (n_f + n_b) * width + 1.0, 3.5)
        fid = net.new_id()
        net.crosswalks.append((fid, cw))
        a = geo.offset(ref, -n_f * width - 2.5)
        b = geo.offset(ref, n_b * width + 2.5)
        lead = int(rng.uniform(10, 25) / geo.LANE_SPACING)
        path = np.concatenate([a[max(0, i_mid - lead): i_mid + 1], geo.line(a[i_mid], b[i_mid], 0.5)[1:],
                               b[i_mid: i_mid + lead][1:]])
        net.ped_crossings.append((path, fid))
    if rng.random() < 0.2:  # speed bump across the forward lanes
        j = int(rng.uniform(0.2, 0.8) * len(ref))
        c = ref[j] + np.array([-np.sin(h[j]), np.cos(h[j])]) * (-n_f * width / 2)
        net.speed_bumps.append((net.new_id(), geo.rectangle(c, h[j], 1.0, n_f * width)))
    if rng.random() < 0.4:
        j = int(rng.uniform(0.2, 0.8) * len(ref))
        c = ref[j] + np.array([-np.sin(h[j]), np.cos(h[j])]) * (-n_f * width - 3.5)
        net.driveways.append((net.new_id(), geo.rectangle(c, h[j], 6.0, 7.0)))
    net.params = {"lane_width": width, "length": length, "curved": curved, "speed_limit": speed,
                  "lanes_forward": n_f, "lanes_backward": n_b}
    return net


def build_merge(rng: np.random.Generator, small: bool = False, scale: float = 1.0) -> rn.RoadNetwork:
    """Main road (forward lanes split in three sections) and an on-ramp feeding an acceleration lane on the right."""
    net = rn.RoadNetwork(template="merge")
    width = float(rng.uniform(3.4, 3.9))
    length = float(rng.uniform(110, 130) if small else rng.uniform(180, 230))
    if scale != 1.0:
        length *= scale
    speed = float(rng.choice([15.6, 17.9]))  # 35 / 40 mph
    n_f = 1 if small else int(rng.choice([1, 2, 2, 3]))
    n_b = 0 if small else int(rng.choice([0, 1, 2]))
    ref = _reference(rng, length, rng.random() < 0.4)
    n = len(ref)
    i0 = int(n * rng.uniform(0.35, 0.45))
    i1 = min(n - 40, i0 + int(rng.uniform(45, 75) / geo.LANE_SPACING))
    secs = [ref[: i0 + 1], ref[i0: i1 + 1], ref[i1:]]
    fwd_secs = []
    for sec in secs:
        fwd, _ = _section(net, sec, n_f, 0, width, speed)
        fwd_secs.append(fwd)
    for k in range(2):
        for a, b in zip(fwd_secs[k], fwd_secs[k + 1]):
            net.link(a, b)
    bwd = [net.add_lane(geo.offset(ref, (j + 0.5) * width)[::-1], speed) for j in range(n_b)]
    for j in range(n_b - 1):
        net.set_neighbours(bwd[j], bwd[j + 1])
        net.add_line(rn.LINE_BROKEN_WHITE, geo.offset(ref, (j + 1) * width))
    if n_b:
        net.add_line(rn.LINE_SOLID_DOUBLE_YELLOW, ref)
    # acceleration lane, parallel to the rightmost main lane over the middle section
    acc = net.add_lane(geo.offset(secs[1], -(n_f + 0.5) * width), speed, dead_end=True)
    net.set_neighbours(fwd_secs[1][-1], acc)
    fid = net.add_line(rn.LINE_BROKEN_WHITE, geo.offset(secs[1], -n_f * width))
    fwd_secs[1][-1].right_line = acc.left_line = fid
    # the ramp: a curve from off to the right into the acceleration lane's start
    h = geo.headings(ref)
    start_h = h[i0]
    angle = float(rng.uniform(0.25, 0.45))
    ramp_len = float(rng.uniform(45, 65) if not small else 35)
    p1 = acc.xy[0]
    # a right-hand arc tangent to the acceleration lane at its start (so the ramp never bulges into the main road),
    # after a straight lead-in from off to the right
    radius = float(rng.uniform(60, 100))
    centre = p1 + radius * np.array([np.sin(start_h), -np.cos(start_h)])
    phis = np.linspace(start_h + angle, start_h, max(8, int(radius * angle / 0.25)))
    arc = centre + radius * np.stack([-np.sin(phis), np.cos(phis)], axis=1)
    lead = max(10.0, ramp_len - radius * angle)
    d0 = np.array([np.cos(start_h + angle), np.sin(start_h + angle)])
    ramp_xy = geo.resample(np.concatenate([geo.line(arc[0] - lead * d0, arc[0], 0.25), arc[1:]]), geo.LANE_SPACING)
    ramp = net.add_lane(ramp_xy, min(speed, 15.6))
    net.link(ramp, acc)
    # road edges (road on the left of travel)
    right_up = geo.offset(secs[0], -n_f * width)
    ramp_left = geo.offset(ramp_xy, width / 2)
    net.add_edge(np.concatenate([right_up, ramp_left[::-1][1:]]))  # main right kerb to the gore, back along the ramp
    ramp_right = geo.offset(ramp_xy, -width / 2)
    acc_right = geo.offset(secs[1], -(n_f + 1) * width)
    taper_len = int(25 / geo.LANE_SPACING)
    down = secs[2]
    lat = -n_f * width - width * np.clip(1 - np.arange(len(down)) / taper_len, 0, 1)
    down_right = geo.offset(down, lat)
    net.add_edge(np.concatenate([ramp_right, acc_right[1:], down_right[1:]]))
    net.add_edge(geo.offset(ref, n_b * width)[::-1] if n_b else ref[::-1].copy())
    net.ped_paths.append(geo.offset(ref, n_b * width + 2.5)[::-1])
    net.ped_paths.append(geo.offset(down, lat - 2.5))
    net.params = {"lane_width": width, "length": length, "speed_limit": speed, "lanes_forward": n_f,
                  "lanes_backward": n_b, "accel_lane_length": float((i1 - i0) * geo.LANE_SPACING),
                  "ramp_angle": angle}
    return net


TEMPLATE_BUILDERS = {
    "multilane": build_multilane,
    "merge": build_merge,
}
