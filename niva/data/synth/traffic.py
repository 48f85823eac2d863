"""The traffic model: agents follow their paths with IDM, obey signals and stop signs, yield, change lanes.

One step (0.1 s) for all agents: (1) poses from stations, (2) a vectorised leader search along each agent's path
ahead, (3) per-agent junction rules that become virtual stopped obstacles (red light, stop sign, denied right of
way, pedestrians waiting at the kerb), (4) IDM acceleration from the nearest obstacle, (5) integration. Right of
way at conflicting junction movements is a reservation ("claim") taken atomically before entering a connector, so
crossing agents never occupy conflicting connectors at once; lower-priority movements also need a time gap to
approaching higher-priority traffic (gap acceptance from the agent's style).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from niva.data.synth import agents as ag
from niva.data.synth import geometry as geo
from niva.data.synth import roadnet as rn
from niva.data.synth import routes
from niva.data.synth import signals as sig

DT = 0.1
WINDOW_STEPS = 32  # leader search: 32 points ...
WINDOW_STRIDE = 4  # ... 2 m apart (path spacing 0.5 m): 64 m ahead
SPACING = routes.SPACING
INF = 1e9
MAX_SPEED = 24.0  # m/s: keeps log speeds inside the official speed histogram range [0, 25]


@dataclass
class Agent:
    type: int
    length: float
    width: float
    height: float
    behaviour: ag.Behaviour
    intention: str
    path: routes.Path
    s: float
    v: float
    spawn_step: int  # simulation step at which it appears (0 = first simulated step)
    lc_plan: tuple[int, int, float, float] | None = None  # (from lane, to lane, s_min, s_max)
    stop_at: float | None = None  # station where a "stop" intention parks
    kerb: tuple[float, int] | None = None  # pedestrians: (station before the crosswalk, crosswalk id)
    route_kind: str = "lane"
    wander_phase: float = 0.0
    wander_freq: float = 0.1
    active: bool = False
    done: bool = False
    a: float = 0.0
    claims: set[int] = field(default_factory=set)
    stop_timer: float = 0.0
    stop_cleared: set[int] = field(default_factory=set)  # connectors whose stop sign this agent has served
    crossed_kerb: bool = False
    lc_done: bool = False
    connectors: list[tuple[float, float, int]] = field(default_factory=list)  # path spans of connectors
    log_xy: list = field(default_factory=list)

    @property
    def is_vehicle_like(self) -> bool:
        return self.type != ag.PEDESTRIAN


def _connector_spans(net: rn.RoadNetwork, path: routes.Path) -> list[tuple[float, float, int]]:
    return [(s0, s1, lid) for s0, s1, lid in path.spans if lid in net.lanes and net.lanes[lid].connector]


class TrafficSim:
    def __init__(self, net: rn.RoadNetwork, agents: list[Agent], rng: np.random.Generator, burn_in: int):
        self.net = net
        self.agents = agents
        self.rng = rng
        self.burn_in = burn_in
        self.claims: dict[int, int] = {}  # connector id -> agent index
        for a in agents:
            a.connectors = _connector_spans(net, a.path)
        self.signal_states: dict[int, int] = {}
        self.L = np.array([a.length for a in agents])
        self.W = np.array([a.width for a in agents])
        self.TYP = np.array([a.type for a in agents])
        self.AMP = np.array([a.behaviour.lateral_wander for a in agents])
        self.PHASE = np.array([a.wander_phase for a in agents])
        self.FREQ = np.array([a.wander_freq for a in agents])
        self._pad_paths()

    # ---------------------------------------------------------------- geometry
    def _pad_paths(self) -> None:
        n = len(self.agents)
        pmax = max(len(a.path.xy) for a in self.agents) + 4
        self.pxy = np.zeros((n, pmax, 2))
        self.ph = np.zeros((n, pmax))
        self.pcap = np.zeros((n, pmax))
        self.plen = np.zeros(n, dtype=np.int64)
        for i in range(len(self.agents)):
            self._set_path_row(i)

    def _set_path_row(self, i: int) -> None:
        p = self.agents[i].path
        if len(p.xy) + 4 > self.pxy.shape[1]:
            extra = len(p.xy) + 4 - self.pxy.shape[1]
            self.pxy = np.pad(self.pxy, ((0, 0), (0, extra), (0, 0)))
            self.ph = np.pad(self.ph, ((0, 0), (0, extra)))
            self.pcap = np.pad(self.pcap, ((0, 0), (0, extra)))
        k = len(p.xy)
        self.pxy[i, :k] = p.xy
        self.pxy[i, k:] = p.xy[-1]
        self.ph[i, :k] = p.heading
        self.ph[i, k:] = p.heading[-1]
        self.pcap[i, :k] = p.speed_cap
        self.pcap[i, k:] = p.speed_cap[-1]
        self.plen[i] = k

    def poses(self, idx: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
        s = np.array([self.agents[i].s for i in idx])
        f = s / SPACING
        k0 = np.clip(f.astype(np.int64), 0, self.plen[idx] - 1)
        k1 = np.minimum(k0 + 1, self.plen[idx] - 1)
        w = np.clip(f - k0, 0.0, 1.0)[:, None]
        xy = self.pxy[idx, k0] * (1 - w) + self.pxy[idx, k1] * w
        h0, h1 = self.ph[idx, k0], self.ph[idx, k1]
        h = h0 + geo.wrap_angle(h1 - h0) * w[:, 0]
        lat = self.AMP[idx] * np.sin(2 * np.pi * self.FREQ[idx] * t + self.PHASE[idx])
        xy = xy + np.stack([-np.sin(h), np.cos(h)], axis=1) * lat[:, None]
        return xy, h

    # ---------------------------------------------------------------- leaders
    def leaders(self, idx: np.ndarray, xy: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Gap (m, bumper to bumper along the path) and speed along the path of the nearest agent in the way."""
        n = len(idx)
        gap = np.full(n, INF)
        vlead = np.zeros(n)
        if n < 2:
            return gap, vlead
        d = xy[None, :, :] - xy[:, None, :]  # i -> j
        dist2 = d[..., 0] ** 2 + d[..., 1] ** 2
        fwd = d[..., 0] * np.cos(h)[:, None] + d[..., 1] * np.sin(h)[:, None]
        reach = WINDOW_STEPS * WINDOW_STRIDE * SPACING + 8.0
        mask = (dist2 < reach * reach) & (fwd > -2.0)
        np.fill_diagonal(mask, False)
        ii, jj = np.nonzero(mask)
        if len(ii) == 0:
            return gap, vlead
        s = np.array([self.agents[i].s for i in idx])
        base = (s / SPACING).astype(np.int64)
        ks = np.arange(0, WINDOW_STEPS) * WINDOW_STRIDE
        widx = base[ii, None] + ks[None]
        ok = widx < self.plen[idx[ii], None]
        widx = np.minimum(widx, self.plen[idx[ii], None] - 1)
        wxy = self.pxy[idx[ii, None], widx]  # [P, K, 2]
        diff = xy[jj][:, None, :] - wxy
        dd = diff[..., 0] ** 2 + diff[..., 1] ** 2
        dd = np.where(ok, dd, INF)
        kmin = dd.argmin(axis=1)
        rows = np.arange(len(ii))
        th = self.ph[idx[ii], widx[rows, kmin]]
        tang = np.stack([np.cos(th), np.sin(th)], axis=1)
        dk = diff[rows, kmin]
        along = (dk * tang).sum(-1)
        # perpendicular distance to the path's local tangent (exact between the window's 2 m samples)
        lateral = np.abs(dk[:, 0] * tang[:, 1] - dk[:, 1] * tang[:, 0])
        typ, L, W = self.TYP[idx], self.L[idx], self.W[idx]
        v = np.array([self.agents[i].v for i in idx])
        ped_i = typ[ii] == ag.PEDESTRIAN
        ped_j = typ[jj] == ag.PEDESTRIAN
        margin = np.where(ped_i & ped_j, 0.4, np.where(ped_j, 1.1, 0.45))
        thr = (W[ii] + W[jj]) / 2 + margin
        hit = (lateral < thr) & (np.abs(along) <= WINDOW_STRIDE * SPACING)
        if not hit.any():
            return gap, vlead
        ii, jj, kmin, th, along = ii[hit], jj[hit], kmin[hit], th[hit], along[hit]
        station_ahead = ks[kmin] * SPACING + along
        rel = h[jj] - th
        ext_j = np.abs(np.cos(rel)) * L[jj] / 2 + np.abs(np.sin(rel)) * W[jj] / 2
        g = station_ahead - L[ii] / 2 - ext_j
        behind = station_ahead <= 0.0
        g = np.where(behind, INF, g)
        vproj = np.maximum(0.0, v[jj] * np.cos(rel))
        order = np.lexsort((g, ii))
        first = np.ones(len(order), dtype=bool)
        first[1:] = ii[order][1:] != ii[order][:-1]
        sel = order[first]
        gap[ii[sel]] = g[sel]
        vlead[ii[sel]] = vproj[sel]
        return gap, vlead

    # ---------------------------------------------------------------- junction rules
    def _signal(self, cid: int) -> int | None:
        if not self.net.signals or cid not in self.signal_states:
            return None
        return self.signal_states[cid]

    def _next_connector(self, a: Agent) -> tuple[float, float, int] | None:
        front = a.s + a.length / 2
        for s0, s1, cid in a.connectors:
            if s1 > a.s - a.length / 2 and (cid in a.claims or front < s0 + 0.5):
                return (s0, s1, cid)
        return None

    def _permitted(self, a: Agent, cid: int, dist: float) -> bool:
        """Whether the signal / sign lets ``a`` proceed (before any right-of-way check)."""
        lane = self.net.lanes[cid]
        if lane.control == "signal":
            st = self._signal(cid)
            if st in sig.STOP_STATES:
                return False
            if st in (sig.CAUTION, sig.ARROW_CAUTION):
                return dist < a.v * a.v / (2 * 3.0) + 0.5  # cannot stop comfortably: go on yellow
            return True
        if lane.control == "stop":
            return cid in a.stop_cleared
        return True

    def _eta_blockers(self, i: int, cid: int, gap_time: float) -> bool:
        """True when a higher-priority agent approaching a conflicting connector is within ``gap_time``."""
        conflicts = self.net.conflicts.get(cid, ())
        if not conflicts:
            return False
        prio = self.net.lanes[cid].priority
        for j, b in enumerate(self.agents):
            if j == i or not b.active or not b.is_vehicle_like:
                continue
            nxt = self._next_connector(b)
            if nxt is None or nxt[2] not in conflicts or nxt[2] in b.claims:
                continue
            other = self.net.lanes[nxt[2]]
            if other.priority <= prio:
                continue
            dist = nxt[0] - (b.s + b.length / 2)
            if dist > 70 or not self._permitted(b, nxt[2], dist):
                continue
            if dist / max(b.v, 1.0) < gap_time:
                return True
        return False

    def _try_claim(self, i: int, cid: int) -> bool:
        a = self.agents[i]
        for c in self.net.conflicts.get(cid, ()):
            holder = self.claims.get(c)
            if holder is not None and holder != i:
                return False
        if self._eta_blockers(i, cid, a.behaviour.gap_acceptance):
            return False
        self.claims[cid] = i
        a.claims.add(cid)
        return True

    def _release(self, i: int) -> None:
        a = self.agents[i]
        for _, s1, cid in a.connectors:
            if cid in a.claims and a.s - a.length / 2 > s1:
                a.claims.discard(cid)
                if self.claims.get(cid) == i:
                    del self.claims[cid]

    def release_all(self, i: int) -> None:
        a = self.agents[i]
        for cid in list(a.claims):
            if self.claims.get(cid) == i:
                del self.claims[cid]
        a.claims.clear()

    def obstacle(self, i: int, vehicles_xy: np.ndarray, vehicles_v: np.ndarray, vehicles_h: np.ndarray) -> float:
        """Station of the nearest virtual stopped obstacle ahead of agent ``i`` (INF if none)."""
        a = self.agents[i]
        front = a.s + a.length / 2
        obs = INF
        if a.stop_at is not None:
            obs = min(obs, a.stop_at)
        if a.type == ag.PEDESTRIAN:
            if a.kerb is not None and not a.crossed_kerb:
                s_k, cw = a.kerb
                if front >= s_k - 0.05:
                    pass
                elif s_k - front < 2.0:
                    if self._kerb_clear(cw, vehicles_xy, vehicles_v, vehicles_h):
                        a.crossed_kerb = True
                    else:
                        obs = min(obs, s_k)
            return obs
        if a.lc_plan is not None and not a.lc_done and self.net.lanes[a.lc_plan[0]].dead_end:
            obs = min(obs, a.lc_plan[3] + 8.0)
        self._release(i)
        nxt = self._next_connector(a)
        if nxt is None:
            return obs
        s0, s1, cid = nxt
        line = s0 - 0.8
        if cid in a.claims:
            lane = self.net.lanes[cid]
            if front < s0 and lane.control == "signal" and not self._permitted(a, cid, s0 - front):
                self.release_all(i)  # the light changed before we reached the line and we can stop
                return min(obs, line)
            return obs
        dist = s0 - front
        lane = self.net.lanes[cid]
        if lane.control == "stop" and cid not in a.stop_cleared:
            if dist < 3.0 and a.v < 0.3:
                a.stop_timer += DT
                if a.stop_timer >= a.behaviour.stop_dwell:
                    a.stop_cleared.add(cid)
            return min(obs, line)
        if not self._permitted(a, cid, dist):
            return min(obs, line)
        claim_dist = a.v * a.v / (2 * a.behaviour.comfort_brake) + 10.0
        if dist <= claim_dist and self._try_claim(i, cid):
            return obs
        if dist <= claim_dist:
            return min(obs, line)
        return obs

    def _kerb_clear(self, cw: int, vxy: np.ndarray, vv: np.ndarray, vh: np.ndarray) -> bool:
        """A pedestrian may step onto crosswalk ``cw``: no road user on it, none moving toward it soon."""
        if len(vxy) == 0:
            return True
        poly = self._crosswalk(cw)
        c = poly.mean(axis=0)
        d = vxy - c
        dist = np.linalg.norm(d, axis=1)
        radius = np.linalg.norm(poly - c, axis=1).max()
        toward = (-(d[:, 0] * np.cos(vh) + d[:, 1] * np.sin(vh))) > 0.0
        on_it = dist < radius + 1.5
        approaching = toward & (vv > 1.0) & (dist < radius + np.maximum(10.0, vv * 6.0))
        return not np.any(on_it | approaching)

    def _crosswalk(self, cw: int) -> np.ndarray:
        if not hasattr(self, "_cw"):
            self._cw = dict(self.net.crosswalks)
        return self._cw[cw]

    # ---------------------------------------------------------------- lane changes
    def _lane_station(self, lane_xy: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        sub = lane_xy[::2]
        d = np.linalg.norm(pts[:, None, :] - sub[None], axis=-1)
        k = d.argmin(axis=1)
        return k * 2 * SPACING, d[np.arange(len(pts)), k]

    def _idm(self, a: Agent, v: float, gap: float, vlead: float) -> float:
        b = a.behaviour
        v0 = max(1.0, self._v0(a))
        ss = b.min_gap + max(0.0, v * b.time_headway + v * (v - vlead) / (2 * np.sqrt(b.max_accel * b.comfort_brake)))
        return b.max_accel * (1 - (v / v0) ** 4 - (ss / max(gap, 0.1)) ** 2)

    def _v0(self, a: Agent) -> float:
        if a.type != ag.VEHICLE:
            return a.behaviour.desired_speed
        lid = a.path.lane_at(a.s)
        return min(MAX_SPEED, a.behaviour.desired_speed_factor * self.net.lanes[lid].speed_limit)

    def try_lane_change(self, i: int, idx: np.ndarray, xy: np.ndarray) -> None:
        a = self.agents[i]
        if a.lc_plan is None or a.lc_done:
            return
        src, dst, s_min, s_max = a.lc_plan
        if not (s_min <= a.s <= s_max):
            return
        lane_b = self.net.lanes[dst].xy
        me = np.where(idx == i)[0][0]
        st, off = self._lane_station(lane_b, xy)
        on_b = (off < 2.2) & (idx != i)
        my_st = st[me]
        lead_gap, lead_v, foll_gap, foll = INF, 0.0, INF, None
        for k in np.nonzero(on_b)[0]:
            other = self.agents[idx[k]]
            g = st[k] - my_st
            if g >= 0:
                gg = g - (a.length + other.length) / 2
                if gg < lead_gap:
                    lead_gap, lead_v = gg, other.v
            else:
                gg = -g - (a.length + other.length) / 2
                if gg < foll_gap:
                    foll_gap, foll = gg, other
        if lead_gap < max(2.0, a.v * 0.6) or foll_gap < 3.0:
            return
        if self._idm(a, a.v, lead_gap, lead_v) < -2.0:
            return
        if foll is not None and self._idm(foll, foll.v, foll_gap, a.v) < -1.5:
            return
        dist = max(12.0, a.v * a.behaviour.lane_change_time)
        a.path = routes.lane_change_path(self.net, a.path, a.s, src, dst, dist, self.rng)
        a.connectors = _connector_spans(self.net, a.path)
        a.lc_done = True
        self._set_path_row(i)

    # ---------------------------------------------------------------- main loop
    def run(self, num_steps: int) -> None:
        """Simulate burn-in + ``num_steps`` steps; agents' ``log_xy`` gets (x, y, heading, v) or None per step."""
        total = self.burn_in + num_steps
        ag_ = self.agents
        T = np.array([a.behaviour.time_headway for a in ag_])
        S0 = np.array([a.behaviour.min_gap for a in ag_])
        AM = np.array([a.behaviour.max_accel for a in ag_])
        BC = np.array([a.behaviour.comfort_brake for a in ag_])
        LA = np.sqrt(np.array([a.behaviour.lateral_accel for a in ag_]))
        LEN = np.array([a.length for a in ag_])
        PED = np.array([a.type == ag.PEDESTRIAN for a in ag_])
        rules = [a.type != ag.PEDESTRIAN or a.kerb is not None or a.stop_at is not None for a in ag_]
        xy_prev = np.zeros((0, 2))
        idx_prev = np.zeros(0, dtype=np.int64)
        for step in range(total):
            t = (step - self.burn_in) * DT
            if self.net.signals is not None:
                self.signal_states = self.net.signals.states_at(t)
            self._spawn(step, idx_prev, xy_prev)
            idx = np.array([i for i, a in enumerate(ag_) if a.active], dtype=np.int64)
            if len(idx) == 0:
                self._record(step, idx, None, None)
                idx_prev, xy_prev = idx, np.zeros((0, 2))
                continue
            xy, h = self.poses(idx, t)
            self._record(step, idx, xy, h)
            gap, vlead = self.leaders(idx, xy, h)
            s = np.array([ag_[i].s for i in idx])
            v = np.array([ag_[i].v for i in idx])
            veh = ~PED[idx]
            obs = np.full(len(idx), INF)
            for k, i in enumerate(idx):
                if rules[i]:
                    obs[k] = self.obstacle(int(i), xy[veh], v[veh], h[veh])
            front = s + LEN[idx] / 2
            og = obs - front
            use_obs = (obs < INF) & (og < gap)
            g = np.where(use_obs, og, gap)
            vl = np.where(use_obs, 0.0, vlead)
            v0 = np.maximum(0.5, np.array([self._v0(ag_[i]) for i in idx]))
            am, bc = AM[idx], BC[idx]
            free = np.maximum(-bc, am * (1 - (v / v0) ** 4))
            ss = S0[idx] + np.maximum(0.0, v * T[idx] + v * (v - vl) / (2 * np.sqrt(am * bc)))
            inter = am * (1 - (v / np.maximum(v0, 1.0)) ** 4 - (ss / np.maximum(g, 0.1)) ** 2)
            acc = np.where(g < INF / 2, np.minimum(inter, free), free)
            acc = np.minimum(acc, self._curve_accel(idx, s, v, bc, LA[idx], PED[idx]))
            acc = np.clip(acc, -8.0, am)
            v_new = np.maximum(0.0, v + acc * DT)
            s_new = s + (v + v_new) / 2 * DT
            end = (self.plen[idx] - 1) * SPACING - 0.25
            for k, i in enumerate(idx):
                a = ag_[i]
                a.a, a.v, a.s = float(acc[k]), float(v_new[k]), float(s_new[k])
                if a.lc_plan is not None and not a.lc_done:
                    self.try_lane_change(int(i), idx, xy)
                if a.s >= end[k]:
                    a.active = False
                    a.done = True
                    self.release_all(int(i))
            idx_prev, xy_prev = idx, xy

    def _curve_accel(self, idx, s, v, bc, sqrt_alat, ped) -> np.ndarray:
        """Braking that keeps each agent able to reach the curvature speed limit of the path ahead."""
        k0 = (s / SPACING).astype(np.int64)
        ks = k0[:, None] + np.arange(0, 120, 4)[None]
        ks = np.minimum(ks, self.plen[idx, None] - 1)
        cap = self.pcap[idx[:, None], ks] * sqrt_alat[:, None]
        d = (ks - k0[:, None]) * SPACING
        allowed = np.sqrt(cap**2 + 2 * bc[:, None] * d).min(axis=1)
        out = -np.minimum(bc * 1.5, (v - allowed) / DT * 0.3 + 0.5)
        return np.where((v <= allowed) | ped, INF, out)

    def _spawn(self, step: int, idx_prev: np.ndarray, xy_prev: np.ndarray) -> None:
        for a in self.agents:
            if a.active or a.done or step < a.spawn_step:
                continue
            start = a.path.xy[min(len(a.path.xy) - 1, int(a.s / SPACING))]
            clear = True
            if len(idx_prev):
                lens = np.array([self.agents[j].length for j in idx_prev])
                d = np.linalg.norm(xy_prev - start, axis=1)
                need = (a.length + lens) / 2 + (1.0 if a.type == ag.PEDESTRIAN else 8.0 + a.v * 1.5)
                clear = not np.any(d < need)
            if clear:
                a.active = True
                a.spawn_step = step
            elif step - a.spawn_step > 25 and a.spawn_step == 0:
                a.done = True  # never fitted in at the start: drop it

    def _record(self, step: int, idx, xy, h) -> None:
        if step < self.burn_in:
            return
        active = set(int(i) for i in idx)
        for k, i in enumerate(idx):
            a = self.agents[i]
            a.log_xy.append((float(xy[k, 0]), float(xy[k, 1]), float(h[k]), a.v))
        for i, a in enumerate(self.agents):
            if i not in active:
                a.log_xy.append(None)
