"""Turn a simulated scene into a WOMD ``scenario_pb2.Scenario`` and its latent ground-truth rows.

Everything WOMD conventions prescribe is applied here, in one place: world placement (random rotation, offset and
road grade), observation noise, occlusion gaps, invalid states written as WOMD writes them (zeros, -1 boxes),
``tracks_to_predict`` / ``objects_of_interest`` / SDC selection, per-step traffic-signal states with stop points,
and the test-split truncation to the 11 history steps.
"""

from __future__ import annotations

import hashlib

import numpy as np
from waymo_open_dataset.protos import scenario_pb2

from niva.data.scenario import CURRENT_TIME_INDEX
from niva.data.synth import agents as ag
from niva.data.synth import geometry as geo
from niva.data.synth import roadnet as rn
from niva.data.synth.traffic import Agent

NUM_STEPS = 91
MPS_TO_MPH = 2.2369362920544


def scenario_id_for(seed: int, split: str, index: int) -> str:
    return hashlib.sha1(f"niva-synth:{seed}:{split}:{index}".encode()).hexdigest()[:16]


def _ar1(rng: np.random.Generator, n: int, sigma: float, rho: float = 0.9) -> np.ndarray:
    """Stationary AR(1) noise: box jitter that is smooth step to step, as tracker noise is."""
    e = rng.normal(0.0, sigma * np.sqrt(1 - rho * rho), n)
    out = np.empty(n)
    out[0] = rng.normal(0.0, sigma)
    for k in range(1, n):
        out[k] = rho * out[k - 1] + e[k]
    return out


class WorldFrame:
    """Random rotation + offset + planar road grade (z)."""

    def __init__(self, rng: np.random.Generator):
        self.theta = float(rng.uniform(-np.pi, np.pi))
        self.offset = rng.uniform(-4000, 4000, 2)
        self.z0 = float(rng.uniform(-30, 120))
        self.grade = rng.normal(0.0, 0.01, 2)

    def z(self, xy: np.ndarray) -> np.ndarray:
        return self.z0 + (np.asarray(xy) - self.offset) @ self.grade


def _points(dst, xy: np.ndarray, z: np.ndarray) -> None:
    add = dst.add
    for (x, y), zz in zip(xy.tolist(), z.tolist()):
        add(x=x, y=y, z=zz)


def _segment_bounds(num_points: int, segment_m: float | None, connector: bool) -> list[int]:
    """Point indices where a written lane centre is cut (consecutive segments share their end point, as WOMD's)."""
    if segment_m is None or connector or num_points < 3:
        return [0, num_points - 1]
    count = max(1, int(round((num_points - 1) * geo.LANE_SPACING / float(segment_m))))
    return sorted({int(round(x)) for x in np.linspace(0, num_points - 1, count + 1)})


def build_map(scenario: scenario_pb2.Scenario, net: rn.RoadNetwork, frame: WorldFrame,
              lane_segment_m: float | None = None) -> None:
    """The map features. ``lane_segment_m``: write each lane centre (but junction connectors, which signals and
    routes reference) as consecutive segments of about that length, chained by entry/exit lanes, with their
    neighbours cut at the same points - the way WOMD stores lanes; None writes one feature per lane (default)."""
    bounds = {lid: _segment_bounds(len(lane.xy), lane_segment_m, lane.connector) for lid, lane in net.lanes.items()}
    seg_ids = {lid: [lid] + [net.new_id() for _ in range(len(b) - 2)] for lid, b in bounds.items()}
    kinds = {fid: kind for fid, kind, _ in net.road_lines}
    for lane in net.lanes.values():
        cuts, ids = bounds[lane.id], seg_ids[lane.id]
        for k, fid in enumerate(ids):
            lo, hi = cuts[k], cuts[k + 1]
            xy = lane.xy[lo : hi + 1]
            f = scenario.map_features.add()
            f.id = fid
            lc = f.lane
            lc.speed_limit_mph = round(lane.speed_limit * MPS_TO_MPH, 1)
            lc.type = lane.lane_type
            lc.interpolating = lane.connector
            _points(lc.polyline, xy, frame.z(xy))
            lc.entry_lanes.extend([seg_ids[e][-1] for e in lane.entry] if k == 0 else [ids[k - 1]])
            lc.exit_lanes.extend([seg_ids[x][0] for x in lane.exit] if k == len(ids) - 1 else [ids[k + 1]])
            last = len(xy) - 1
            for nb_id, dst in ((lane.left, lc.left_neighbors), (lane.right, lc.right_neighbors)):
                if nb_id is None:
                    continue
                nb_cuts, nb_ids = bounds[nb_id], seg_ids[nb_id]
                j = k if nb_cuts == cuts else min(k, len(nb_ids) - 1)
                nb = dst.add()
                nb.feature_id = nb_ids[j]
                nb.self_start_index, nb.self_end_index = 0, last
                nb.neighbor_start_index, nb.neighbor_end_index = 0, nb_cuts[j + 1] - nb_cuts[j]
            for line_id, dst in ((lane.left_line, lc.left_boundaries), (lane.right_line, lc.right_boundaries)):
                if line_id is None:
                    continue
                b = dst.add()
                b.lane_start_index, b.lane_end_index = 0, last
                b.boundary_feature_id = line_id
                b.boundary_type = kinds[line_id]
    for fid, kind, xy in net.road_lines:
        f = scenario.map_features.add()
        f.id = fid
        f.road_line.type = kind
        _points(f.road_line.polyline, xy, frame.z(xy))
    for fid, kind, xy in net.road_edges:
        f = scenario.map_features.add()
        f.id = fid
        f.road_edge.type = kind
        _points(f.road_edge.polyline, xy, frame.z(xy))
    for fid, lanes, pos in net.stop_signs:
        f = scenario.map_features.add()
        f.id = fid
        f.stop_sign.lane.extend(seg_ids[lid][-1] if lid in seg_ids else lid for lid in lanes)
        f.stop_sign.position.x, f.stop_sign.position.y = float(pos[0]), float(pos[1])
        f.stop_sign.position.z = float(frame.z(pos[None])[0])
    for group, attr in ((net.crosswalks, "crosswalk"), (net.speed_bumps, "speed_bump"), (net.driveways, "driveway")):
        for fid, poly in group:
            f = scenario.map_features.add()
            f.id = fid
            _points(getattr(f, attr).polygon, poly, frame.z(poly))


def build_signals(scenario: scenario_pb2.Scenario, net: rn.RoadNetwork, frame: WorldFrame) -> None:
    for step in range(NUM_STEPS):
        dms = scenario.dynamic_map_states.add()
        if net.signals is None:
            continue
        states = net.signals.states_at(step * 0.1)
        for lid in net.signal_lanes:
            ls = dms.lane_states.add()
            ls.lane = lid
            ls.state = states[lid]
            sp = net.lanes[lid].xy[0]
            ls.stop_point.x, ls.stop_point.y = float(sp[0]), float(sp[1])
            ls.stop_point.z = float(frame.z(sp[None])[0])


def _choose_tracks_to_predict(rng, valid: np.ndarray, speed: np.ndarray, types: np.ndarray, sdc: int) -> list[int]:
    n = len(valid)
    good = [i for i in range(n) if i != sdc and valid[i, CURRENT_TIME_INDEX] and valid[i].mean() > 0.85]
    if not good:
        good = [i for i in range(n) if i != sdc and valid[i, CURRENT_TIME_INDEX]]
    moving = np.array([speed[i][valid[i]].max(initial=0.0) > 1.0 for i in good], dtype=float)
    w = np.array([{ag.VEHICLE: 1.0, ag.CYCLIST: 1.5, ag.PEDESTRIAN: 1.0}[types[i]] for i in good]) * (0.3 + moving)
    if not good:
        return []
    k = min(len(good), int(rng.integers(2, 9)))  # WOMD: up to 8 (about 5 on average)
    return sorted(rng.choice(good, size=k, replace=False, p=w / w.sum()).tolist())


def assemble(
    net: rn.RoadNetwork,
    agents: list[Agent],
    rng: np.random.Generator,
    scenario_id: str,
    noise: bool = True,
    lane_segment_m: float | None = None,
) -> tuple[scenario_pb2.Scenario, list[dict]]:
    frame = WorldFrame(rng)
    net.transform(frame.theta, frame.offset)
    rot = geo.rotation(frame.theta)
    keep = [a for a in agents if any(s is not None for s in a.log_xy)]
    n = len(keep)
    x = np.zeros((n, NUM_STEPS))
    y = np.zeros((n, NUM_STEPS))
    h = np.zeros((n, NUM_STEPS))
    v = np.zeros((n, NUM_STEPS))
    valid = np.zeros((n, NUM_STEPS), dtype=bool)
    for i, a in enumerate(keep):
        for t, st in enumerate(a.log_xy[:NUM_STEPS]):
            if st is None:
                continue
            p = rot @ np.array(st[:2]) + frame.offset
            x[i, t], y[i, t] = p
            h[i, t] = st[2] + frame.theta
            v[i, t] = st[3]
            valid[i, t] = True
    types = np.array([a.type for a in keep])
    # SDC: a vehicle valid over all steps, nearest the scene centre at the current step (the designated one first)
    full = [i for i in range(n) if types[i] == ag.VEHICLE and valid[i].all()]
    if keep and keep[0] is agents[0] and valid[0].all():
        sdc = 0
    elif full:
        now = CURRENT_TIME_INDEX
        c = np.array([x[:, now][valid[:, now]].mean(), y[:, now][valid[:, now]].mean()])
        sdc = min(full, key=lambda i: np.hypot(x[i, now] - c[0], y[i, now] - c[1]))
    else:
        veh = [i for i in range(n) if types[i] == ag.VEHICLE and valid[i, CURRENT_TIME_INDEX]]
        sdc = max(veh or range(n), key=lambda i: valid[i].sum())
    ttp = _choose_tracks_to_predict(rng, valid, v, types, sdc)
    # occlusion gaps for a few agents that are neither SDC nor predicted (never at the current step)
    for i in range(n):
        if i == sdc or i in ttp or rng.random() > 0.08:
            continue
        t0 = int(rng.integers(0, NUM_STEPS - 8))
        t1 = t0 + int(rng.integers(2, 8))
        if t0 <= CURRENT_TIME_INDEX <= t1:
            continue
        valid[i, t0:t1] = False
    order = rng.permutation(n)  # WOMD track order carries no meaning
    position = {int(old): new for new, old in enumerate(order)}
    ids = rng.choice(np.arange(1, 4000), size=n, replace=False)

    scenario = scenario_pb2.Scenario()
    scenario.scenario_id = scenario_id
    scenario.timestamps_seconds.extend([round(0.1 * t, 6) for t in range(NUM_STEPS)])
    scenario.current_time_index = CURRENT_TIME_INDEX
    for old in order:
        a = keep[old]
        tr = scenario.tracks.add()
        tr.id = int(ids[old])
        tr.object_type = int(a.type)
        if noise:
            nx, ny = _ar1(rng, NUM_STEPS, 0.02), _ar1(rng, NUM_STEPS, 0.02)
            nh = _ar1(rng, NUM_STEPS, 0.004)
            nl, nw = rng.normal(0, 0.01, NUM_STEPS), rng.normal(0, 0.01, NUM_STEPS)
        else:
            nx = ny = nh = nl = nw = np.zeros(NUM_STEPS)
        zc = frame.z(np.stack([x[old], y[old]], axis=1)) + a.height / 2
        cx, cy = (x[old] + nx).tolist(), (y[old] + ny).tolist()
        hh = geo.wrap_angle(h[old] + nh).tolist()
        vx, vy = (v[old] * np.cos(h[old])).tolist(), (v[old] * np.sin(h[old])).tolist()
        ll, ww, zz = (a.length + nl).tolist(), (a.width + nw).tolist(), zc.tolist()
        add = tr.states.add
        for t in range(NUM_STEPS):
            if not valid[old, t]:
                add(length=-1.0, width=-1.0, height=-1.0)
                continue
            add(center_x=cx[t], center_y=cy[t], center_z=zz[t], length=ll[t], width=ww[t], height=a.height,
                heading=hh[t], velocity_x=vx[t], velocity_y=vy[t], valid=True)
    scenario.sdc_track_index = position[sdc]
    for i in ttp:
        rp = scenario.tracks_to_predict.add()
        rp.track_index = position[i]
        rp.difficulty = 2 if keep[i].intention != "straight" else 1
    if len(ttp) >= 1 and rng.random() < 0.5:
        cand = [sdc] + ttp
        best, pair = np.inf, None
        for ii in range(len(cand)):
            for jj in range(ii + 1, len(cand)):
                a, b = cand[ii], cand[jj]
                both = valid[a] & valid[b]
                if both.any():
                    d = np.hypot(x[a] - x[b], y[a] - y[b])[both].min()
                    if d < best:
                        best, pair = d, (a, b)
        if pair is not None and best < 15.0:
            scenario.objects_of_interest.extend([int(ids[pair[0]]), int(ids[pair[1]])])
    build_map(scenario, net, frame, lane_segment_m)
    build_signals(scenario, net, frame)

    rows = []
    ttp_set = set(ttp)
    for old in order:
        a = keep[old]
        b = a.behaviour
        lane0 = a.path.spans[0][2]
        limit = net.lanes[lane0].speed_limit if lane0 in net.lanes else None
        desired = b.desired_speed if a.type != ag.VEHICLE else b.desired_speed_factor * (limit or 0.0)
        rows.append({
            "scenario_id": scenario_id,
            "object_id": int(ids[old]),
            "track_index": position[int(old)],
            "agent_type": ag.TYPE_NAMES[a.type],
            "style": b.style,
            "desired_speed": float(desired),
            "desired_speed_factor": b.desired_speed_factor if a.type == ag.VEHICLE else float("nan"),
            "speed_limit": float(limit) if limit is not None else float("nan"),
            "time_headway": b.time_headway,
            "max_accel": b.max_accel,
            "comfort_brake": b.comfort_brake,
            "min_gap": b.min_gap,
            "lateral_wander": b.lateral_wander,
            "gap_acceptance": b.gap_acceptance,
            "stop_dwell": b.stop_dwell,
            "lateral_accel": b.lateral_accel,
            "lane_change_time": b.lane_change_time,
            "intention": a.intention,
            "intention_id": ag.INTENTION_ID[a.intention],
            "route_kind": a.route_kind,
            "entry_lane_id": int(lane0) if lane0 in net.lanes else -1,
            "template": net.template,
            "is_sdc": bool(old == sdc),
            "is_sim_agent": bool(valid[old, CURRENT_TIME_INDEX]),
            "is_tracks_to_predict": bool(old in ttp_set),
            "num_valid_steps": int(valid[old].sum()),
        })
    return scenario, rows


def truncate_to_history(scenario: scenario_pb2.Scenario) -> scenario_pb2.Scenario:
    """The test-split view: only the first ``current_time_index + 1`` steps, like WOMD's testing files."""
    out = scenario_pb2.Scenario()
    out.CopyFrom(scenario)
    keep = CURRENT_TIME_INDEX + 1
    del out.timestamps_seconds[keep:]
    for tr in out.tracks:
        del tr.states[keep:]
    del out.dynamic_map_states[keep:]
    return out
