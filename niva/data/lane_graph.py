"""Which manoeuvre a trajectory performs, read off the map's lane graph (no ground truth needed).

Used by the controllability study (``niva control-study``) to judge rollouts under a forced intention and to say
which manoeuvres are *feasible* from an agent's lane, and by training with ``NivaConfig.intention_labels=
"lane_graph"`` (``manoeuvre_labels``: the logged future's label as a training agent's intention code), on
synthetic and real (WOMD) maps alike: only the lane centres, their ``entry_lanes`` / ``exit_lanes``,
``left_neighbors`` / ``right_neighbors`` and the ``interpolating`` flag (lanes through a junction: "connectors")
are read.

Manoeuvres (the synthetic generator's intention names, ``niva.data.synth.agents.INTENTIONS``):
``turn_left``, ``straight``, ``turn_right``, ``lane_change_left``, ``lane_change_right``, ``stop``; the
classifier can also answer ``undecided`` (the agent has not yet done anything that tells the manoeuvres apart:
it waits before a junction or in a queue, or is still driving towards a junction) and ``other`` (the end pose is
on no lane reachable from the start, or on no lane at all: off the road, driving against the lanes).

Rules (the numbers are module constants):
- *Lane of a pose*: the lane point nearest in ``distance + HEADING_WEIGHT * |heading error|``, among points within
  ``MATCH_DISTANCE`` m and ``MATCH_HEADING`` rad; none -> no lane. A pose on a connector is read as standing on
  the connector's entry lane for the start of a search (the connectors leaving one entry overlap at their start,
  so which one it "is on" is not yet decided).
- *Movement of a connector*: its heading change end - start (over ~2 m at each end); > ``TURN_ANGLE`` left,
  < -``TURN_ANGLE`` right, else straight.
- *Classification* of (start pose, end pose, mean speed over the last second, the other agents' end positions):
  1. the end lane among the lanes reachable forward from the start lane (``exit_lanes``, any depth): reached
     through a connector -> that connector's movement (committed); without one -> ``straight`` (not committed);
     else among the lanes reachable forward from a left (right) neighbour - up to two hops sideways - of any
     non-connector lane on the way -> ``lane_change_left`` (``_right``, committed); else ``other``;
  2. a committed label is the answer;
  3. an agent that ends at a standstill (under ``STOP_SPEED`` m/s) is ``undecided`` if it is waiting - another
     agent's centre within ``QUEUE_DISTANCE`` m ahead and ``QUEUE_LATERAL`` m sideways (a queue), or within
     ``JUNCTION_WAIT`` m of the end of a lane that leads into a junction, or on a connector - and ``stop``
     otherwise (it stopped of its own accord);
  4. a moving agent labelled ``straight`` whose lane still leads to a junction offering more than one movement is
     ``undecided`` (it has not reached the choice); otherwise the label of step 1 stands.
- *Feasible* from a start pose and speed ``v``, within the reach ``v * horizon + 0.5 * REACH_ACCEL * horizon^2``
  (m) along the lanes: a turn if a connector of that movement starts within reach; ``straight`` if a straight
  connector does, or the lanes go on for the whole reach without a connector (a lane without exits, the map's
  edge, counts as going on); a lane change if a non-connector lane within reach has a neighbour on that side;
  ``stop`` always.

On the 64 synthetic validation scenarios the classifier reads the LOGGED futures of the 720 studied vehicles and
cyclists as their true intention for 87 % of those it does not call ``undecided`` (42 % are undecided: 8 s
often end in a queue or at a red light); ``niva control-study`` reports this check (``classifier_check``)
beside every forced figure.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from niva.data.scenario import AgentType, MapPolylines, MapType, ScenarioArrays

MANOEUVRES = ("turn_left", "straight", "turn_right", "lane_change_left", "lane_change_right", "stop")
OTHER = "other"
UNDECIDED = "undecided"
LABELS = MANOEUVRES + (UNDECIDED, OTHER)

MATCH_DISTANCE = 3.5  # m
MATCH_HEADING = math.pi / 3  # rad
HEADING_WEIGHT = 2.0  # m per rad in the matching cost
TURN_ANGLE = math.radians(30.0)
STOP_SPEED = 0.5  # m/s over the last second
QUEUE_DISTANCE = 12.0  # m: a standing agent with another agent's centre this close ahead is queueing
QUEUE_LATERAL = 1.8  # m: ... and this close sideways (in the agent's frame)
JUNCTION_WAIT = 8.0  # m: a standing agent this close to the end of a lane that leads into a junction is waiting
REACH_ACCEL = 1.0  # m/s^2: how much faster than its current speed an agent may get within the horizon
MAX_DEPTH = 12  # lanes along one forward search
MAX_SIDE_HOPS = 2
LABELLED_TYPES = (AgentType.VEHICLE, AgentType.CYCLIST)  # the agents that drive on the lanes
MIN_LABEL_STEPS = 40  # logged future steps an agent needs before its future is read as a manoeuvre


def wrap_angle(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


@dataclass(frozen=True)
class PoseLane:
    """The lane a pose was matched to (``lane`` = feature id) and the distance along it (m) from its start."""

    lane: int
    station: float


class LaneGraph:
    """The lanes of one map (world frame) with their links, for matching, classification and feasibility."""

    def __init__(self, map_: MapPolylines):
        lanes = np.flatnonzero(map_.feature_type == MapType.LANE)
        self.ids: list[int] = []
        self.points: dict[int, np.ndarray] = {}
        self.length: dict[int, float] = {}
        self.station: dict[int, np.ndarray] = {}
        self.connector: dict[int, bool] = {}
        self.movement: dict[int, str | None] = {}
        self.exits: dict[int, list[int]] = {}
        self.entries: dict[int, list[int]] = {}
        self.left: dict[int, list[int]] = {}
        self.right: dict[int, list[int]] = {}
        xs, hs, owner = [], [], []
        for f in lanes:
            pts = map_.polyline(int(f))[:, :2].astype(np.float64)
            if len(pts) < 2:
                continue
            lid = int(map_.feature_id[f])
            seg = np.diff(pts, axis=0)
            seg_len = np.hypot(seg[:, 0], seg[:, 1])
            head = np.arctan2(seg[:, 1], seg[:, 0])
            head = np.concatenate([head, head[-1:]])
            self.ids.append(lid)
            self.points[lid] = pts
            self.station[lid] = np.concatenate([[0.0], np.cumsum(seg_len)])
            self.length[lid] = float(seg_len.sum())
            self.connector[lid] = bool(map_.interpolating[f])
            self.exits[lid] = [int(x) for x in map_.exit_lanes.row(int(f))]
            self.entries[lid] = [int(x) for x in map_.entry_lanes.row(int(f))]
            self.left[lid] = [int(x) for x in map_.left_neighbors.row(int(f))]
            self.right[lid] = [int(x) for x in map_.right_neighbors.row(int(f))]
            turn = float(wrap_angle(_end_heading(pts, -1) - _end_heading(pts, 0)))
            self.movement[lid] = None if not self.connector[lid] else (
                "left" if turn > TURN_ANGLE else "right" if turn < -TURN_ANGLE else "straight")
            xs.append(pts)
            hs.append(head)
            owner.append(np.full(len(pts), len(self.ids) - 1))
        known = set(self.ids)
        for table in (self.exits, self.entries, self.left, self.right):
            for k in table:
                table[k] = [x for x in table[k] if x in known and x != k]
        self._xy = np.concatenate(xs) if xs else np.zeros((0, 2))
        self._heading = np.concatenate(hs) if hs else np.zeros(0)
        self._owner = np.concatenate(owner) if owner else np.zeros(0, np.int64)
        self._offset = np.concatenate([[0], np.cumsum([len(p) for p in xs])]) if xs else np.zeros(1, np.int64)
        self._forward_cache: dict[int, dict[int, str | None]] = {}

    # ------------------------------------------------------------------------------------------ matching
    def match(self, x: float, y: float, heading: float) -> PoseLane | None:
        """The lane of a pose (see the module docstring), or None."""
        if len(self._xy) == 0 or not (math.isfinite(x) and math.isfinite(y) and math.isfinite(heading)):
            return None
        d = np.hypot(self._xy[:, 0] - x, self._xy[:, 1] - y)
        dh = np.abs(wrap_angle(self._heading - heading))
        ok = (d < MATCH_DISTANCE) & (dh < MATCH_HEADING)
        if not ok.any():
            return None
        cost = np.where(ok, d + HEADING_WEIGHT * dh, np.inf)
        p = int(np.argmin(cost))
        k = int(self._owner[p])
        lid = self.ids[k]
        return PoseLane(lid, float(self.station[lid][p - self._offset[k]]))

    def start_lanes(self, at: PoseLane) -> tuple[list[int], float]:
        """Where a forward search starts from a matched pose: its lane, or a connector's entry lanes (then the
        station is the entry lane's end). Returns (lanes, distance already travelled along the first lane)."""
        if self.connector[at.lane] and self.entries[at.lane]:
            return list(self.entries[at.lane]), max(self.length[e] for e in self.entries[at.lane])
        return [at.lane], at.station

    # ------------------------------------------------------------------------------------------ searches
    def forward(self, starts: list[int]) -> dict[int, str | None]:
        """Every lane reachable forward from ``starts`` -> the movement of the first connector on the way there
        (None: no connector; breadth first, so the shortest way decides)."""
        key = tuple(sorted(starts))
        if len(key) == 1 and key[0] in self._forward_cache:
            return self._forward_cache[key[0]]
        out: dict[int, str | None] = {}
        queue: deque = deque()
        for s in starts:
            out[s] = self.movement[s]
            queue.append((s, self.movement[s], 0))
        while queue:
            lane, move, depth = queue.popleft()
            if depth >= MAX_DEPTH:
                continue
            for nxt in self.exits[lane]:
                if nxt in out:
                    continue
                m = move if move is not None else self.movement[nxt]
                out[nxt] = m
                queue.append((nxt, m, depth + 1))
        if len(key) == 1:
            self._forward_cache[key[0]] = out
        return out

    def _sideways(self, lanes, side: str) -> set[int]:
        """Lanes reachable forward from neighbours on ``side`` (up to MAX_SIDE_HOPS) of the non-connectors."""
        table = self.left if side == "left" else self.right
        frontier = {lane for lane in lanes if not self.connector[lane]}
        seen: set[int] = set()
        reached: set[int] = set()
        for _ in range(MAX_SIDE_HOPS):
            nbrs = {n for lane in frontier for n in table[lane]} - seen - set(lanes)
            if not nbrs:
                break
            seen |= nbrs
            fwd: set[int] = set()
            for n in nbrs:
                fwd |= set(self.forward([n]))
            reached |= fwd
            frontier = {lane for lane in fwd if not self.connector[lane]}
        return reached - set(lanes)

    def route(self, start: PoseLane | None, end: PoseLane | None) -> tuple[str, bool]:
        """(turn_left / straight / turn_right / lane_change_left / lane_change_right / other, committed): the
        route part of :meth:`classify`; ``committed`` = the agent went through a connector or changed lanes."""
        if start is None or end is None:
            return OTHER, False
        starts, _ = self.start_lanes(start)
        fwd = self.forward(starts)
        if end.lane in fwd:
            move = fwd[end.lane]
            return {"left": "turn_left", "right": "turn_right"}.get(move or "", "straight"), move is not None
        in_left = end.lane in self._sideways(fwd, "left")
        in_right = end.lane in self._sideways(fwd, "right")
        if in_left != in_right:
            return ("lane_change_left" if in_left else "lane_change_right"), True
        return OTHER, False

    def classify(self, start_pose, end_pose, end_speed: float, others_xy=None) -> str:
        """The manoeuvre from ``start_pose`` (x, y, heading) to ``end_pose`` (x, y, heading), with the mean speed
        over the last second ``end_speed`` (m/s) and the other agents' positions at the end ``others_xy`` [M, 2]
        (optional: the queue test). See the module docstring."""
        start = self.match(*map(float, start_pose))
        end = self.match(*map(float, end_pose))
        label, committed = self.route(start, end)
        if committed:
            return label
        if float(end_speed) < STOP_SPEED:
            return UNDECIDED if self.waiting(end, end_pose, others_xy) else "stop"
        if label == "straight" and self.choice_ahead(end):
            return UNDECIDED
        return label

    def choice_ahead(self, at: PoseLane | None) -> bool:
        """Whether the first connectors ahead of a lane offer more than one movement (a junction not yet taken)."""
        if at is None:
            return False
        moves = {m for lane, m in self.forward([at.lane]).items() if m is not None}
        return len(moves) > 1

    def waiting(self, end: PoseLane | None, end_pose, others_xy=None) -> bool:
        """A standing agent that waits for something: in a queue (another agent's centre within
        ``QUEUE_DISTANCE`` m ahead and ``QUEUE_LATERAL`` m sideways) or at a junction's entrance (within
        ``JUNCTION_WAIT`` m of the end of a lane whose exits are connectors, or on a connector)."""
        x, y, h = map(float, end_pose)
        if others_xy is not None and len(others_xy):
            o = np.asarray(others_xy, np.float64).reshape(-1, 2)
            dx, dy = o[:, 0] - x, o[:, 1] - y
            lx = math.cos(h) * dx + math.sin(h) * dy
            ly = -math.sin(h) * dx + math.cos(h) * dy
            if np.any((lx > 0.1) & (lx < QUEUE_DISTANCE) & (np.abs(ly) < QUEUE_LATERAL)):
                return True
        if end is None:
            return False
        if self.connector[end.lane]:
            return True
        leads_in = any(self.connector[n] for n in self.exits[end.lane])
        return leads_in and self.length[end.lane] - end.station < JUNCTION_WAIT

    def feasible(self, start_pose, speed: float, horizon: float = 8.0) -> set[str]:
        """Manoeuvres feasible within ``horizon`` s from a pose (x, y, heading) at ``speed`` m/s."""
        out = {"stop"}
        start = self.match(*map(float, start_pose))
        if start is None:
            return out
        reach = max(0.0, float(speed)) * horizon + 0.5 * REACH_ACCEL * horizon ** 2
        starts, travelled = self.start_lanes(start)
        # (lane, distance along the lanes at the lane's start, movement so far)
        queue: deque = deque((s, -travelled, None) for s in starts)
        seen: set[int] = set()
        while queue:
            lane, at, move = queue.popleft()
            if lane in seen or at > reach:
                continue
            seen.add(lane)
            if self.connector[lane] and move is None:
                move = self.movement[lane]
                out.add({"left": "turn_left", "right": "turn_right"}.get(move, "straight"))
            if not self.connector[lane]:
                for side, table in (("left", self.left), ("right", self.right)):
                    if table[lane]:
                        out.add(f"lane_change_{side}")
            end = at + self.length[lane]
            nxt = self.exits[lane]
            if move is None and (end >= reach or not nxt):
                out.add("straight")
            for n in nxt:
                queue.append((n, end, move))
        return out


def _end_heading(pts: np.ndarray, which: int) -> float:
    """Heading of a polyline at its start (``which`` = 0) or end (-1), over its first / last ~2 m."""
    seg = np.diff(pts, axis=0)
    seg_len = np.hypot(seg[:, 0], seg[:, 1])
    order = range(len(seg)) if which == 0 else range(len(seg) - 1, -1, -1)
    acc, vec = 0.0, np.zeros(2)
    for i in order:
        vec += seg[i]
        acc += seg_len[i]
        if acc >= 2.0:
            break
    return float(math.atan2(vec[1], vec[0]))


def end_speed(xy: np.ndarray, valid: np.ndarray | None = None, dt: float = 0.1, steps: int = 10) -> float:
    """Mean speed (m/s) over the last ``steps`` valid steps of a trajectory [T, 2] (consecutive valid pairs)."""
    xy = np.asarray(xy, np.float64)
    valid = np.ones(len(xy), bool) if valid is None else np.asarray(valid, bool)
    idx = np.flatnonzero(valid)
    if len(idx) < 2:
        return 0.0
    idx = idx[-(steps + 1):]
    d = np.hypot(*np.diff(xy[idx], axis=0).T)
    t = np.diff(idx) * dt
    return float(d.sum() / max(t.sum(), 1e-9))


def logged_manoeuvre(arr: ScenarioArrays, graph: LaneGraph, track: int) -> str:
    """The label of ``track``'s LOGGED future (valid at the current step, with a valid future step): the
    classifier from its pose now to its last valid pose, with its speed over its last second and the other agents
    valid at that step as a possible queue ahead."""
    tr, now = arr.tracks, arr.current_time_index
    v = tr.valid[track]
    e = int((np.flatnonzero(v[now + 1:]) + now + 1)[-1])
    others = [o for o in range(tr.num_tracks) if o != track and tr.valid[o, e]]
    return graph.classify((tr.x[track, now], tr.y[track, now], tr.heading[track, now]),
                          (tr.x[track, e], tr.y[track, e], tr.heading[track, e]),
                          end_speed(np.stack([tr.x[track], tr.y[track]], -1), v),
                          np.stack([tr.x[others, e], tr.y[others, e]], -1))


def labelled_tracks(arr: ScenarioArrays, min_future_steps: int = MIN_LABEL_STEPS) -> np.ndarray:
    """Track indices whose logged future can be read as a manoeuvre: vehicles and cyclists valid at the current
    step with at least ``min_future_steps`` valid future steps (the controllability study's agents, less the
    sim-agent condition)."""
    tr, now = arr.tracks, arr.current_time_index
    if now + 1 >= tr.num_steps:
        return np.zeros(0, np.int64)
    ok = tr.valid[:, now] & np.isin(tr.object_type, LABELLED_TYPES) & (tr.valid[:, now + 1:].sum(1) >= min_future_steps)
    return np.flatnonzero(ok)


def manoeuvre_code(label: str) -> int:
    """A classifier label's intention code: its index in :data:`MANOEUVRES`, -1 for ``undecided`` / ``other``."""
    return MANOEUVRES.index(label) if label in MANOEUVRES else -1


def manoeuvre_labels(arr: ScenarioArrays, tracks: np.ndarray, min_future_steps: int = MIN_LABEL_STEPS) -> np.ndarray:
    """int64 [len(tracks)]: for each track its logged future's manoeuvre as an index into :data:`MANOEUVRES`,
    or -1 (no label: not a vehicle or cyclist, too short a future, ``undecided`` or ``other``). The weak labels of
    ``NivaConfig.intention_labels="lane_graph"``: read off the map, so they exist on WOMD as on synthetic data."""
    out = np.full(len(tracks), -1, np.int64)
    wanted = set(int(t) for t in labelled_tracks(arr, min_future_steps))
    rows = [i for i, t in enumerate(tracks) if int(t) in wanted]
    if not rows:
        return out
    graph = LaneGraph(arr.map)
    for i in rows:
        out[i] = manoeuvre_code(logged_manoeuvre(arr, graph, int(tracks[i])))
    return out
