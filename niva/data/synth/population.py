"""Who is in a scene: agent types, intentions, routes and start states, sampled for one road network.

The intention is drawn first and the route is built to realise it (turn at the junction, change lanes, stop), so
the intention label in the latent table is the cause of the trajectory, not a post-hoc classification.
"""

from __future__ import annotations

import numpy as np

from niva.data.synth import agents as ag
from niva.data.synth import geometry as geo
from niva.data.synth import roadnet as rn
from niva.data.synth import routes
from niva.data.synth.traffic import Agent

VEHICLE_INTENTIONS = {
    "four_way": {"turn_left": 0.25, "straight": 0.45, "turn_right": 0.22, "stop": 0.08},
    "t_junction": {"turn_left": 0.35, "straight": 0.30, "turn_right": 0.27, "stop": 0.08},
    "multilane": {"straight": 0.52, "lane_change_left": 0.19, "lane_change_right": 0.19, "stop": 0.10},
    "merge": {"straight": 0.55, "lane_change_left": 0.2, "lane_change_right": 0.15, "stop": 0.10},
}
MOVE_OF = {"turn_left": "left", "turn_right": "right", "straight": "straight"}


def _start_lanes(net: rn.RoadNetwork, intention: str, cyclist: bool) -> list[tuple[rn.Lane, str | None]]:
    """(start lane, junction movement) pairs that can realise ``intention``."""
    out = []
    for lane in net.lanes.values():
        if lane.connector or lane.dead_end:
            continue
        if cyclist and lane.right is not None:
            continue
        moves = routes.movements_from(net, lane)
        entry = not lane.entry
        if intention in MOVE_OF:
            mv = MOVE_OF[intention]
            if mv in moves and entry:
                out.append((lane, mv))
            elif mv == "straight" and not moves and (entry or net.lanes[lane.entry[0]].connector):
                out.append((lane, None))  # corridor lanes and junction exits: drive on
        elif intention == "stop":
            if entry or not moves:
                out.append((lane, None))
        elif intention in ("lane_change_left", "lane_change_right"):
            nb = lane.left if intention == "lane_change_left" else lane.right
            if nb is not None and not net.lanes[nb].dead_end and not moves and entry:
                out.append((lane, None))
            if intention == "lane_change_left" and entry and lane.exit:
                nxt = net.lanes[lane.exit[0]]
                if nxt.dead_end:
                    out.append((lane, None))  # the on-ramp: a mandatory merge to the left
    return out


def _lc_plan(net: rn.RoadNetwork, path: routes.Path, intention: str, s0: float, lc_dist: float):
    for a, b, lid in path.spans:
        lane = net.lanes[lid]
        nb = lane.left if intention == "lane_change_left" else lane.right
        if nb is None or net.lanes[nb].dead_end or b < s0 + 10:
            continue
        lo = max(a + 3.0, s0 + 3.0)
        hi = b - lc_dist - 4.0
        if lane.dead_end:
            hi = b - 14.0
        if hi > lo:
            return (lid, nb, lo, hi)
    return None


def _first_connector(net: rn.RoadNetwork, path: routes.Path) -> float | None:
    for a, _, lid in path.spans:
        if net.lanes[lid].connector:
            return a
    return None


def _inside(poly: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Point-in-convex-polygon (counter-clockwise or clockwise) test."""
    sign = None
    ok = np.ones(len(pts), dtype=bool)
    for k in range(len(poly)):
        a, b = poly[k], poly[(k + 1) % len(poly)]
        cr = (b[0] - a[0]) * (pts[:, 1] - a[1]) - (b[1] - a[1]) * (pts[:, 0] - a[0])
        if sign is None:
            sign = np.sign(np.median(cr)) or 1.0
        ok &= cr * sign >= -1e-9
    return ok


def sample_population(net: rn.RoadNetwork, rng: np.random.Generator, num_agents: int, burn_in: int,
                      num_steps: int) -> list[Agent]:
    has_peds = bool(net.ped_paths or net.ped_crossings)
    n_ped = int(round(num_agents * rng.uniform(0.05, 0.25))) if has_peds and num_agents >= 8 else 0
    n_ped = min(n_ped, max(0, num_agents - 4))
    n_cyc = int(rng.binomial(num_agents - n_ped, 0.06))
    n_veh = num_agents - n_ped - n_cyc
    agents: list[Agent] = []
    path_cache: dict[tuple, routes.Path] = {}

    def path_for(seq: list[int], bias: float) -> routes.Path:
        key = (tuple(seq), bias)
        if key not in path_cache:
            path_cache[key] = routes.build_path(net, seq, lateral_bias=bias)
        return path_cache[key]

    placed: list[tuple[np.ndarray, float]] = []

    def clear(pos: np.ndarray, length: float, margin: float) -> bool:
        return all(np.linalg.norm(pos - p) > (length + lp) / 2 + margin for p, lp in placed)

    probs = VEHICLE_INTENTIONS[net.template]
    names = list(probs)
    weights = np.array([probs[k] for k in names])
    weights = weights / weights.sum()
    for k in range(n_veh + n_cyc):
        cyclist = k >= n_veh
        typ = ag.CYCLIST if cyclist else ag.VEHICLE
        style = float(rng.normal())
        beh = ag.sample_behaviour(rng, typ, style)
        L, W, H = ag.sample_box(rng, typ)
        sdc = k == 0
        entering = (not sdc) and rng.random() < 0.25
        for attempt in range(30):
            if attempt == 15 and not sdc:
                entering = True  # the scene is full at the start: this agent enters later instead
            intention = str(rng.choice(names, p=weights))
            if cyclist and intention.startswith("lane_change"):
                intention = "straight"
            cands = _start_lanes(net, intention, cyclist)
            if not cands:
                continue
            lane, mv = cands[int(rng.integers(len(cands)))]
            seq = routes.follow(net, lane, mv, rng)
            bias = -0.6 if cyclist else 0.0
            path = path_for(seq, bias)
            first_conn = _first_connector(net, path)
            if entering or (sdc and rng.random() < 0.7):
                s0 = 0.0
            else:
                hi = (first_conn - 10.0) if first_conn is not None else path.length * 0.65
                if mv is None and first_conn is None and lane.entry:
                    hi = path.length * 0.6
                if hi <= 1.0:
                    continue
                s0 = float(rng.uniform(0.0, hi))
            pos = path.xy[int(s0 / routes.SPACING)]
            if not entering and not clear(pos, L, 5.0):
                continue
            v_lim = beh.desired_speed if typ != ag.VEHICLE else beh.desired_speed_factor * lane.speed_limit
            v0 = float(v_lim * rng.uniform(0.6, 1.0))
            if first_conn is not None:
                d = max(0.0, first_conn - s0 - 12.0)
                v0 = min(v0, float(np.sqrt(2 * 1.5 * d)))
            agent = Agent(type=typ, length=L, width=W, height=H, behaviour=beh, intention=intention, path=path,
                          s=s0, v=v0, spawn_step=0, wander_phase=float(rng.uniform(0, 2 * np.pi)),
                          wander_freq=float(rng.uniform(0.05, 0.15)))
            if intention.startswith("lane_change"):
                plan = _lc_plan(net, path, intention, s0, max(15.0, v_lim * beh.lane_change_time))
                if plan is None:
                    continue
                agent.lc_plan = plan
            if intention == "stop":
                lo = s0 + 15.0
                hi = (first_conn - 3.0) if first_conn is not None else path.length - 10.0
                if hi <= lo:
                    continue
                agent.stop_at = float(rng.uniform(lo, hi))
            if entering:
                agent.spawn_step = int(rng.integers(burn_in, burn_in + num_steps - 10))
            elif sdc:
                agent.spawn_step = max(0, burn_in - int(rng.integers(12, 30)))
                need = v_lim * ((burn_in + num_steps - agent.spawn_step) * 0.1) + 15.0
                if path.length - s0 < need and intention != "stop":
                    agent.intention = "stop"
                    agent.stop_at = path.length - 12.0
            else:
                placed.append((pos, L))
            agent.route_kind = "lane"
            agents.append(agent)
            break
    for _ in range(n_ped):
        style = float(rng.normal())
        beh = ag.sample_behaviour(rng, ag.PEDESTRIAN, style)
        L, W, H = ag.sample_box(rng, ag.PEDESTRIAN)
        entering = rng.random() < 0.2
        for attempt in range(16):
            if attempt == 8:
                entering = True
            crossing = bool(net.ped_crossings) and rng.random() < 0.45
            if crossing:
                xy, cw = net.ped_crossings[int(rng.integers(len(net.ped_crossings)))]
            else:
                xy = net.ped_paths[int(rng.integers(len(net.ped_paths)))]
            if rng.random() < 0.5:
                xy = xy[::-1]
            xy = geo.offset(geo.resample(xy, routes.SPACING), -0.8 + rng.uniform(-0.3, 0.3))  # keep right
            xy = geo.resample(xy, routes.SPACING)
            h = geo.headings(xy)
            path = routes.Path(xy=xy, heading=h, speed_cap=np.full(len(xy), 50.0),
                               spans=[(0.0, (len(xy) - 1) * 0.5, -1)])
            kerb = None
            if crossing:
                inside = _inside(dict(net.crosswalks)[cw], xy)
                if not inside.any():
                    continue
                s_k = float(np.argmax(inside)) * routes.SPACING - 0.6
                kerb = (s_k, cw)
                hi = s_k - 1.0
            else:
                hi = path.length - 8.0
            if hi <= 0.5:
                continue
            s0 = 0.0 if entering else float(rng.uniform(0.0, hi))
            pos = xy[int(s0 / routes.SPACING)]
            if not entering and not clear(pos, L, 0.6):
                continue
            intention = "stop" if (not crossing and rng.random() < 0.12) else "straight"
            agent = Agent(type=ag.PEDESTRIAN, length=L, width=W, height=H, behaviour=beh, intention=intention,
                          path=path, s=s0, v=beh.desired_speed * float(rng.uniform(0.7, 1.0)), spawn_step=0,
                          kerb=kerb, route_kind="crosswalk" if crossing else "sidewalk",
                          wander_phase=float(rng.uniform(0, 2 * np.pi)), wander_freq=float(rng.uniform(0.1, 0.3)))
            agent.behaviour.lateral_wander = min(agent.behaviour.lateral_wander, 0.1)
            if intention == "stop":
                agent.stop_at = s0 + 0.3
                agent.v = 0.0
            if entering:
                agent.spawn_step = int(rng.integers(burn_in, burn_in + num_steps - 10))
            else:
                placed.append((pos, L))
            agents.append(agent)
            break
    return agents
