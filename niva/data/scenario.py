"""Typed arrays of one WOMD ``Scenario``: the one source of truth for agents, map and traffic signals.

``scenario_from_proto`` turns a parsed ``scenario_pb2.Scenario`` into a frozen :class:`ScenarioArrays` in the
world frame (the proto's own coordinates, metres, radians), keeping every value the proto holds: the map keeps its
ORIGINAL points (the fast metric engine needs the exact road edges); :func:`resample_polylines` derives a
fixed-spacing copy for the cache and the model. Only protobuf and numpy are needed (no TensorFlow).

Conventions: ``N`` tracks, ``T`` steps (91 for training/validation, 11 for the test split), ``F`` map features,
``P`` map points, ``L`` signal-controlled lanes. Values at invalid steps are kept exactly as the proto holds them
(WOMD writes -1 for invalid boxes and 0 for invalid positions): always read them together with ``valid``.
"""

from __future__ import annotations

import dataclasses
import enum
from dataclasses import dataclass

import numpy as np

from niva.errors import NivaError

# The current step ("now": the last history step) of every WOMD scenario. The official submission config hard-codes
# it (submission_specs.SubmissionConfig.current_time_index); the sim-agent mask must use the same index as
# `submission_specs.is_valid_sim_agent`, not the proto's field. The one definition for every layer.
CURRENT_TIME_INDEX = 10
# Steps a WOMD scenario has: 91 (training / validation: 1.1 s history, now, 8 s future) or 11 (test: history only).
WOMD_NUM_STEPS = (91, 11)


class ScenarioFormatError(ValueError, NivaError):
    """A Scenario proto is internally inconsistent (e.g. tracks of different lengths)."""

    def __init__(self, scenario_id: str, field: str, reason: str):
        self.scenario_id = scenario_id
        self.field = field
        self.reason = reason
        super().__init__(f"scenario {scenario_id!r}: field {field}: {reason}")

    def __reduce__(self):  # picklable, so the error crosses from worker processes intact
        return type(self), (self.scenario_id, self.field, self.reason)


class AgentType(enum.IntEnum):
    """``scenario_pb2.Track.ObjectType`` (same integer values)."""

    UNSET = 0
    VEHICLE = 1
    PEDESTRIAN = 2
    CYCLIST = 3
    OTHER = 4


class MapType(enum.IntEnum):
    """Which ``MapFeature.feature_data`` oneof a map feature holds (UNSET: the proto sets none)."""

    UNSET = 0
    LANE = 1
    ROAD_LINE = 2
    ROAD_EDGE = 3
    STOP_SIGN = 4
    CROSSWALK = 5
    SPEED_BUMP = 6
    DRIVEWAY = 7


# oneof field name -> MapType, in the proto's declaration order.
_ONEOF_TO_TYPE = {
    "lane": MapType.LANE,
    "road_line": MapType.ROAD_LINE,
    "road_edge": MapType.ROAD_EDGE,
    "stop_sign": MapType.STOP_SIGN,
    "crosswalk": MapType.CROSSWALK,
    "speed_bump": MapType.SPEED_BUMP,
    "driveway": MapType.DRIVEWAY,
}
POLYGON_TYPES = (MapType.CROSSWALK, MapType.SPEED_BUMP, MapType.DRIVEWAY)


class SignalState(enum.IntEnum):
    """``map_pb2.TrafficSignalLaneState.State`` (same integer values); UNKNOWN also means "no state this step"."""

    UNKNOWN = 0
    ARROW_STOP = 1
    ARROW_CAUTION = 2
    ARROW_GO = 3
    STOP = 4
    CAUTION = 5
    GO = 6
    FLASHING_STOP = 7
    FLASHING_CAUTION = 8


@dataclass(frozen=True, eq=False)
class Ragged:
    """A list of variable-length integer rows in CSR form: row ``i`` is ``values[start[i]:start[i + 1]]``."""

    start: np.ndarray  # int64 [K + 1], start[0] == 0, non-decreasing
    values: np.ndarray  # int64 [start[-1]]

    def row(self, i: int) -> np.ndarray:
        return self.values[self.start[i] : self.start[i + 1]]

    def lengths(self) -> np.ndarray:
        return np.diff(self.start)

    def __len__(self) -> int:
        return len(self.start) - 1

    @staticmethod
    def from_rows(rows: list[list[int]] | list[np.ndarray]) -> "Ragged":
        start = np.zeros(len(rows) + 1, np.int64)
        start[1:] = np.cumsum([len(r) for r in rows])
        values = np.concatenate([np.asarray(r, np.int64) for r in rows]) if start[-1] else np.zeros(0, np.int64)
        return Ragged(start, values)


@dataclass(frozen=True, eq=False)
class Tracks:
    """Every track of the scenario, in the proto's track order (index i here = ``scenario.tracks[i]``).

    Per-step fields are float32 [N, T] in the world frame; values at steps where ``valid`` is False are the raw
    proto values (WOMD: -1 / 0), never interpolated.
    """

    object_id: np.ndarray  # int64 [N]: Track.id, unique within a scenario; the join key for rollouts/submissions.
    object_type: np.ndarray  # int8 [N]: AgentType (0 unset, 1 vehicle, 2 pedestrian, 3 cyclist, 4 other).
    x: np.ndarray  # float32 [N, T] m: box centre x (world frame; proto center_x, a double).
    y: np.ndarray  # float32 [N, T] m: box centre y.
    z: np.ndarray  # float32 [N, T] m: box centre z.
    heading: np.ndarray  # float32 [N, T] rad: yaw of the box's forward axis, counter-clockwise from +x.
    vx: np.ndarray  # float32 [N, T] m/s: velocity x (world frame).
    vy: np.ndarray  # float32 [N, T] m/s: velocity y.
    length: np.ndarray  # float32 [N, T] m: box extent along heading.
    width: np.ndarray  # float32 [N, T] m: box extent across heading.
    height: np.ndarray  # float32 [N, T] m: box vertical extent.
    valid: np.ndarray  # bool [N, T]: the state at this step was observed.

    @property
    def num_tracks(self) -> int:
        return len(self.object_id)

    @property
    def num_steps(self) -> int:
        return self.valid.shape[1]


@dataclass(frozen=True, eq=False)
class MapPolylines:
    """All map features as CSR polylines; feature ``f`` owns ``points[start[f]:start[f + 1]]``.

    Feature order is the proto's ``map_features`` order. Stop signs are 1-point polylines (their position);
    crosswalks, speed bumps and driveways are polygons (the vertices as given, the ring is NOT closed by repeating
    the first point). Lane attributes are per feature (length F) with neutral values for non-lanes, so one index
    addresses everything about a feature.
    """

    feature_id: np.ndarray  # int64 [F]: MapFeature.id; lane ids are what signals and lane links refer to.
    feature_type: np.ndarray  # int8 [F]: MapType.
    feature_subtype: np.ndarray  # int8 [F]: LaneCenter.LaneType / RoadLine.RoadLineType / RoadEdge.RoadEdgeType; 0
    start: np.ndarray  # int64 [F + 1]: CSR offsets into points.
    points: np.ndarray  # float32 [P, 3] m: x, y, z in the world frame.
    speed_limit_mph: np.ndarray  # float32 [F] mph: LaneCenter.speed_limit_mph (0 = unknown or not a lane).
    interpolating: np.ndarray  # bool [F]: LaneCenter.interpolating (lane through an intersection / lane change).
    entry_lanes: Ragged  # [F] rows of lane feature ids that flow into this lane (LaneCenter.entry_lanes).
    exit_lanes: Ragged  # [F] rows of lane feature ids this lane flows into (LaneCenter.exit_lanes).
    left_neighbors: Ragged  # [F] rows of neighbouring lane ids on the left (LaneNeighbor.feature_id).
    right_neighbors: Ragged  # [F] rows of neighbouring lane ids on the right.
    stop_sign_lanes: Ragged  # [F] rows of lane ids a stop sign controls (StopSign.lane); empty for non-stop-signs.
    spacing: float = 0.0  # m: point spacing after resample_polylines; 0.0 = the original points.

    @property
    def num_features(self) -> int:
        return len(self.feature_id)

    def polyline(self, f: int) -> np.ndarray:
        """Points of feature ``f``, float32 [n, 3]."""
        return self.points[self.start[f] : self.start[f + 1]]

    def is_polygon(self) -> np.ndarray:
        """bool [F]: features whose points form a closed ring (crosswalk, speed bump, driveway)."""
        return np.isin(self.feature_type, np.array(POLYGON_TYPES, np.int8))

    def counts_by_type(self) -> dict[str, int]:
        """Number of features per MapType name (lower case), every type listed."""
        counts = np.bincount(self.feature_type.astype(np.int64), minlength=len(MapType))
        return {t.name.lower(): int(counts[t]) for t in MapType}

    def bounds(self) -> tuple[float, float, float, float] | None:
        """(x_min, y_min, x_max, y_max) of all points, or None for an empty map."""
        if len(self.points) == 0:
            return None
        lo = self.points[:, :2].min(axis=0)
        hi = self.points[:, :2].max(axis=0)
        return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])


@dataclass(frozen=True, eq=False)
class TrafficSignals:
    """Traffic-light state per step for every lane that has a state at any step (the union over steps)."""

    lane_id: np.ndarray  # int64 [L]: controlled lane feature ids, sorted ascending.
    state: np.ndarray  # int8 [T, L]: SignalState per step; UNKNOWN (0) where the lane has no state that step.
    stop_point: np.ndarray  # float32 [L, 3] m: stop line point per lane (the last one given; NaN if never given).

    @property
    def num_lanes(self) -> int:
        return len(self.lane_id)


@dataclass(frozen=True, eq=False)
class ScenarioArrays:
    """One scenario as typed arrays, world frame. Produced by :func:`scenario_from_proto` or the cache."""

    scenario_id: str  # Scenario.scenario_id (hex string): the join key across rollouts, submissions, metrics.
    timestamps: np.ndarray  # float64 [T] s: Scenario.timestamps_seconds (step 10 is "now").
    current_time_index: int  # Scenario.current_time_index (10 in WOMD): the last observed step.
    sdc_index: int  # index into tracks of the self-driving car (Scenario.sdc_track_index).
    tracks: Tracks
    # bool [N]: valid at step 10 (= submission_specs.is_valid_sim_agent); all False if T <= 10.
    is_sim_agent: np.ndarray
    is_eval_agent: np.ndarray  # bool [N]: tracks_to_predict plus the SDC (= get_evaluation_sim_agent_ids).
    objects_of_interest: np.ndarray  # int64 [K]: Scenario.objects_of_interest (object ids, may be empty).
    map: MapPolylines
    signals: TrafficSignals
    num_dynamic_map_states: int  # len(Scenario.dynamic_map_states) as given (may be < T or 0).

    @property
    def num_steps(self) -> int:
        return len(self.timestamps)

    @property
    def sim_agent_ids(self) -> np.ndarray:
        """int64 object ids to simulate, in track order (the order rollouts use)."""
        return self.tracks.object_id[self.is_sim_agent]

    @property
    def eval_agent_ids(self) -> np.ndarray:
        """int64 object ids that are scored, in track order."""
        return self.tracks.object_id[self.is_eval_agent]

    def replace(self, **changes) -> "ScenarioArrays":
        return dataclasses.replace(self, **changes)


# --------------------------------------------------------------------------------------------------- conversion


def _tracks_from_proto(scenario, num_steps: int) -> Tracks:
    n = len(scenario.tracks)
    values = np.zeros((9, n, num_steps), np.float64)
    valid = np.zeros((n, num_steps), bool)
    object_id = np.zeros(n, np.int64)
    object_type = np.zeros(n, np.int8)
    for i, track in enumerate(scenario.tracks):
        if len(track.states) != num_steps:
            raise ScenarioFormatError(
                scenario.scenario_id,
                f"tracks[{i}].states",
                f"{len(track.states)} states, expected {num_steps} (the number of timestamps)",
            )
        object_id[i] = track.id
        object_type[i] = track.object_type
        rows = [
            (s.center_x, s.center_y, s.center_z, s.heading, s.velocity_x, s.velocity_y, s.length, s.width, s.height,
             s.valid)
            for s in track.states
        ]  # one pass over the states: attribute access dominates the conversion time
        if rows:
            table = np.array(rows, np.float64)
            values[:, i] = table[:, :9].T
            valid[i] = table[:, 9] != 0
    if len(np.unique(object_id)) != n:
        raise ScenarioFormatError(scenario.scenario_id, "tracks.id", "object ids are not unique")
    v = values.astype(np.float32)
    return Tracks(object_id, object_type, v[0], v[1], v[2], v[3], v[4], v[5], v[6], v[7], v[8], valid)


def _map_from_proto(scenario) -> MapPolylines:
    f_count = len(scenario.map_features)
    feature_id = np.zeros(f_count, np.int64)
    feature_type = np.zeros(f_count, np.int8)
    subtype = np.zeros(f_count, np.int8)
    speed = np.zeros(f_count, np.float32)
    interp = np.zeros(f_count, bool)
    lengths = np.zeros(f_count, np.int64)
    coords: list[float] = []
    entry: list[list[int]] = []
    exit_: list[list[int]] = []
    left: list[list[int]] = []
    right: list[list[int]] = []
    stop_lanes: list[list[int]] = []
    for f, feature in enumerate(scenario.map_features):
        feature_id[f] = feature.id
        which = feature.WhichOneof("feature_data")
        feature_type[f] = _ONEOF_TO_TYPE[which] if which else MapType.UNSET
        data = getattr(feature, which) if which else None
        pts = ()
        rows = [[], [], [], [], []]
        if which == "lane":
            subtype[f] = data.type
            speed[f] = data.speed_limit_mph
            interp[f] = data.interpolating
            pts = data.polyline
            rows[0] = list(data.entry_lanes)
            rows[1] = list(data.exit_lanes)
            rows[2] = [nb.feature_id for nb in data.left_neighbors]
            rows[3] = [nb.feature_id for nb in data.right_neighbors]
        elif which in ("road_line", "road_edge"):
            subtype[f] = data.type
            pts = data.polyline
        elif which == "stop_sign":
            pts = (data.position,)
            rows[4] = list(data.lane)
        elif which in ("crosswalk", "speed_bump", "driveway"):
            pts = data.polygon
        lengths[f] = len(pts)
        for p in pts:
            coords.extend((p.x, p.y, p.z))
        entry.append(rows[0])
        exit_.append(rows[1])
        left.append(rows[2])
        right.append(rows[3])
        stop_lanes.append(rows[4])
    start = np.zeros(f_count + 1, np.int64)
    start[1:] = np.cumsum(lengths)
    points = np.asarray(coords, np.float64).astype(np.float32).reshape(-1, 3)
    return MapPolylines(
        feature_id=feature_id,
        feature_type=feature_type,
        feature_subtype=subtype,
        start=start,
        points=points,
        speed_limit_mph=speed,
        interpolating=interp,
        entry_lanes=Ragged.from_rows(entry),
        exit_lanes=Ragged.from_rows(exit_),
        left_neighbors=Ragged.from_rows(left),
        right_neighbors=Ragged.from_rows(right),
        stop_sign_lanes=Ragged.from_rows(stop_lanes),
    )


def _signals_from_proto(scenario, num_steps: int) -> TrafficSignals:
    dms = scenario.dynamic_map_states
    if len(dms) > num_steps:
        raise ScenarioFormatError(
            scenario.scenario_id, "dynamic_map_states", f"{len(dms)} entries for {num_steps} steps"
        )
    lane_ids = sorted({ls.lane for step in dms for ls in step.lane_states})
    column = {lane: j for j, lane in enumerate(lane_ids)}
    state = np.zeros((num_steps, len(lane_ids)), np.int8)
    stop_point = np.full((len(lane_ids), 3), np.nan, np.float32)
    for t, step in enumerate(dms):
        for ls in step.lane_states:
            j = column[ls.lane]
            state[t, j] = ls.state
            if ls.HasField("stop_point"):
                stop_point[j] = (ls.stop_point.x, ls.stop_point.y, ls.stop_point.z)
    return TrafficSignals(np.asarray(lane_ids, np.int64), state, stop_point)


def scenario_from_proto(scenario) -> ScenarioArrays:
    """Convert one ``scenario_pb2.Scenario`` into :class:`ScenarioArrays` (original map points, world frame).

    ``T`` is the number of timestamps (or, if the proto has none, the length of the first track). Raises
    :class:`ScenarioFormatError` naming the scenario and field when the proto is inconsistent.
    """
    sid = scenario.scenario_id
    if len(scenario.timestamps_seconds):
        num_steps = len(scenario.timestamps_seconds)
        timestamps = np.asarray(scenario.timestamps_seconds, np.float64)
    else:
        num_steps = len(scenario.tracks[0].states) if len(scenario.tracks) else 0
        timestamps = np.arange(num_steps, dtype=np.float64) * 0.1
    tracks = _tracks_from_proto(scenario, num_steps)
    n = tracks.num_tracks
    if n and not 0 <= scenario.sdc_track_index < n:
        raise ScenarioFormatError(sid, "sdc_track_index", f"{scenario.sdc_track_index} not in [0, {n})")
    if num_steps > CURRENT_TIME_INDEX:
        is_sim = tracks.valid[:, CURRENT_TIME_INDEX].copy()
    else:
        is_sim = np.zeros(n, bool)
    is_eval = np.zeros(n, bool)
    if n:
        is_eval[scenario.sdc_track_index] = True
    for k, req in enumerate(scenario.tracks_to_predict):
        if not 0 <= req.track_index < n:
            raise ScenarioFormatError(sid, f"tracks_to_predict[{k}].track_index", f"{req.track_index} not in [0, {n})")
        is_eval[req.track_index] = True
    return ScenarioArrays(
        scenario_id=sid,
        timestamps=timestamps,
        current_time_index=int(scenario.current_time_index),
        sdc_index=int(scenario.sdc_track_index),
        tracks=tracks,
        is_sim_agent=is_sim,
        is_eval_agent=is_eval,
        objects_of_interest=np.asarray(scenario.objects_of_interest, np.int64),
        map=_map_from_proto(scenario),
        signals=_signals_from_proto(scenario, num_steps),
        num_dynamic_map_states=len(scenario.dynamic_map_states),
    )


def validate_scenario(arrays: ScenarioArrays, require_sim_agents: bool = False) -> None:
    """Raise :class:`ScenarioFormatError` unless ``arrays`` is a WOMD scenario the jobs can use.

    :func:`scenario_from_proto` checks that the proto is consistent; this adds what WOMD guarantees and every job
    relies on (an empty or foreign record parses as a Scenario with none of it): a scenario id, 91 or 11 steps,
    ``current_time_index`` 10, at least one track and, with ``require_sim_agents`` (rollouts), at least one track
    valid at step 10 to simulate.
    """
    sid = arrays.scenario_id
    if not sid:
        raise ScenarioFormatError(sid, "scenario_id", "empty (an empty record, or not a WOMD Scenario)")
    if arrays.num_steps not in WOMD_NUM_STEPS:
        raise ScenarioFormatError(sid, "timestamps_seconds", f"{arrays.num_steps} steps, expected 91 "
                                  f"(training / validation) or 11 (testing)")
    if arrays.current_time_index != CURRENT_TIME_INDEX:
        raise ScenarioFormatError(sid, "current_time_index", f"{arrays.current_time_index}, expected "
                                  f"{CURRENT_TIME_INDEX}")
    if arrays.tracks.num_tracks == 0:
        raise ScenarioFormatError(sid, "tracks", "no tracks")
    if require_sim_agents and not arrays.is_sim_agent.any():
        raise ScenarioFormatError(sid, f"tracks[*].states[{CURRENT_TIME_INDEX}].valid",
                                  f"no track is valid at step {CURRENT_TIME_INDEX}: no agent to simulate")


# --------------------------------------------------------------------------------------------------- resampling


def _resample_one(pts: np.ndarray, spacing: float, closed: bool) -> np.ndarray:
    """Points at arc length 0, s, 2s, ... plus the end point (float64 in, float64 out)."""
    if len(pts) < 2:
        return pts
    if closed:
        pts = np.concatenate([pts, pts[:1]])
    seg = np.linalg.norm(np.diff(pts[:, :2], axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    total = arc[-1]
    if total <= 0.0:
        return pts[:1]
    n = int(np.floor(total / spacing))
    s = np.arange(n + 1, dtype=np.float64) * spacing
    if total - s[-1] > 1e-6 * spacing:
        s = np.append(s, total)
    out = np.stack([np.interp(s, arc, pts[:, k]) for k in range(3)], axis=1)
    if closed and len(out) > 1:
        out = out[:-1]  # the end of the ring is its start again
    return out


def resample_polylines(map_: MapPolylines, spacing: float) -> MapPolylines:
    """A copy of ``map_`` with every polyline resampled to points ``spacing`` metres apart along its length (xy arc
    length, z interpolated).

    Both ends are kept (the last gap may be shorter); polygons are resampled around their closed ring and still
    not closed explicitly; 1-point features (stop signs) and features without points are unchanged. Pure: the
    input is not modified. ``spacing <= 0`` returns ``map_`` itself.
    """
    if spacing <= 0:
        return map_
    closed = map_.is_polygon()
    parts = []
    for f in range(map_.num_features):
        pts = map_.points[map_.start[f] : map_.start[f + 1]].astype(np.float64)
        parts.append(_resample_one(pts, spacing, bool(closed[f])))
    start = np.zeros(map_.num_features + 1, np.int64)
    start[1:] = np.cumsum([len(p) for p in parts])
    points = np.concatenate(parts).astype(np.float32) if start[-1] else np.zeros((0, 3), np.float32)
    return dataclasses.replace(map_, start=start, points=points, spacing=float(spacing))
