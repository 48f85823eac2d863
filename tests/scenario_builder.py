"""The one builder of hand-made WOMD ``Scenario`` protos (official ``scenario_pb2``) for tests, and the named scenes.

Why hand-made: the tests must not depend on the synthetic generator's evolving defaults, every value is known, and
the official metric is slow, so the scenes stay small. ``build_scenario`` assembles a proto from its parts (tracks
of per-step states, map features, per-step signal states); each preset below describes one scene with it:

- ``full_scenario`` / ``history_only_scenario`` / ``minimal_scenario``: the data layer's scenes (every map feature
  type, late signals, invalid steps, late and vanishing agents; the test split's 11 steps; a small valid one);
- ``two_lane_scenario``: the runner, sampler and submission tests' road, whose future can be set to a sentinel;
- ``scoring_scenario``: the official-metric tests' road (a light that turns red, a crosswalk, few edge points);
- ``parity_scenario``: the fast-metric parity scenes (geometry for every branch of the official features).

Only the fields a part names are set: WOMD leaves an invalid step's pose unset, and the serialized bytes of each
preset are part of what the data tests compare.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence

import numpy as np
from waymo_open_dataset.protos import map_pb2, scenario_pb2

NUM_STEPS = 91
CURRENT = 10  # "now": the last history step
NUM_FUTURE = NUM_STEPS - CURRENT - 1
STEP_S = 0.1
FUTURE_SENTINEL = 98765.0  # ``two_lane_scenario(future_sentinel=True)``: every future x, so a leak is visible

XYZ = tuple[float, float] | tuple[float, float, float]
LaneSignal = tuple[int, int, XYZ]  # (lane id, TrafficSignalLaneState.State, stop point)
_POLYGONS = ("crosswalk", "speed_bump", "driveway")
_SIGNAL = map_pb2.TrafficSignalLaneState


def point(x: float, y: float, z: float = 0.0) -> map_pb2.MapPoint:
    return map_pb2.MapPoint(x=float(x), y=float(y), z=float(z))


def track(track_id: int, object_type: int, states: Iterable[Mapping[str, float | bool]]) -> scenario_pb2.Track:
    """A track from its per-step ``ObjectState`` fields (a step sets only the fields it names)."""
    return scenario_pb2.Track(id=track_id, object_type=object_type,
                              states=[scenario_pb2.ObjectState(**s) for s in states])


def feature(feature_id: int, kind: str | None = None, points: Iterable[XYZ] = (), **fields) -> map_pb2.MapFeature:
    """One map feature: ``kind`` names its data (``lane``, ``road_line``, ``road_edge``, ``stop_sign``, ``crosswalk``,
    ``speed_bump``, ``driveway``), ``points`` its polyline (the polygon of the last three), ``fields`` the rest of
    it; no ``kind``: a feature with no data."""
    if kind is None:
        return map_pb2.MapFeature(id=feature_id)
    pts = [point(*p) for p in points]
    if pts:
        fields["polygon" if kind in _POLYGONS else "polyline"] = pts
    return map_pb2.MapFeature(id=feature_id, **{kind: fields})


def add_signals(scenario: scenario_pb2.Scenario, steps: Iterable[Iterable[LaneSignal]]) -> None:
    """One ``dynamic_map_states`` entry per step (an empty one for a step without signals)."""
    for lanes in steps:
        scenario.dynamic_map_states.add(lane_states=[_SIGNAL(lane=lane, state=state, stop_point=point(*stop))
                                                     for lane, state, stop in lanes])


def build_scenario(scenario_id: str, *, num_steps: int = NUM_STEPS, tracks: Iterable[scenario_pb2.Track] = (),
                   features: Iterable[map_pb2.MapFeature] = (), signals: Iterable[Iterable[LaneSignal]] = (),
                   tracks_to_predict: Iterable[int | tuple[int, int]] = (), objects_of_interest: Sequence[int] = (),
                   rounded_timestamps: bool = True) -> scenario_pb2.Scenario:
    """A scenario with "now" at step 10 and track 0 as the SDC. ``tracks_to_predict``: track indices, or
    (index, difficulty) pairs; ``rounded_timestamps=False`` keeps ``t * 0.1`` unrounded (0.30000000000000004 ...)."""
    sc = scenario_pb2.Scenario(scenario_id=scenario_id, current_time_index=CURRENT, sdc_track_index=0)
    sc.timestamps_seconds.extend([round(t * STEP_S, 6) if rounded_timestamps else t * STEP_S
                                  for t in range(num_steps)])
    sc.tracks.extend(tracks)
    for entry in tracks_to_predict:
        index, difficulty = entry if isinstance(entry, tuple) else (entry, None)
        sc.tracks_to_predict.add(track_index=index, **({} if difficulty is None else {"difficulty": difficulty}))
    sc.objects_of_interest.extend(objects_of_interest)
    sc.map_features.extend(features)
    add_signals(sc, signals)
    return sc


def history_only(scenario: scenario_pb2.Scenario) -> scenario_pb2.Scenario:
    """The test-split view of a scenario: 11 steps of tracks, timestamps and signals."""
    out = scenario_pb2.Scenario()
    out.CopyFrom(scenario)
    for tr in out.tracks:
        del tr.states[CURRENT + 1:]
    del out.timestamps_seconds[CURRENT + 1:]
    del out.dynamic_map_states[CURRENT + 1:]
    return out


# --- the data layer's scenes -------------------------------------------------------------------------------------

def make_track(track_id: int, object_type: int, num_steps: int, valid_steps, x0: float, y0: float,
               speed: float = 5.0, heading: float = 0.0, size=(4.5, 2.0, 1.6)) -> scenario_pb2.Track:
    """A track moving straight at ``speed`` (z rising 0.01 m per step); invalid steps carry WOMD's placeholder
    values (-1 box, no pose)."""
    valid_steps = set(valid_steps)
    length, width, height = size
    vx, vy = speed * math.cos(heading), speed * math.sin(heading)

    def state(t: int) -> dict:
        if t not in valid_steps:
            return {"length": -1.0, "width": -1.0, "height": -1.0, "valid": False}
        return {"center_x": x0 + speed * math.cos(heading) * STEP_S * t,
                "center_y": y0 + speed * math.sin(heading) * STEP_S * t, "center_z": 0.5 + 0.01 * t,
                "length": length, "width": width, "height": height, "heading": heading, "velocity_x": vx,
                "velocity_y": vy, "valid": True}

    return track(track_id, object_type, [state(t) for t in range(num_steps)])


def every_feature_map() -> list[map_pb2.MapFeature]:
    """One feature of every type (plus one with no data), ids 100.. in a fixed order."""
    lane, edge, line = map_pb2.LaneCenter, map_pb2.RoadEdge, map_pb2.RoadLine
    return [
        feature(100, "lane", [(0.0, 0.0, 0.0), (10.0, 0.0, 0.0), (20.0, 0.0, 1.0)], type=lane.TYPE_SURFACE_STREET,
                speed_limit_mph=25.0, exit_lanes=[101],
                left_neighbors=[{"feature_id": 102, "self_start_index": 0, "self_end_index": 2}]),
        feature(101, "lane", [(20.0, 0.0, 1.0), (20.0, 7.5, 1.0)], type=lane.TYPE_FREEWAY, interpolating=True,
                entry_lanes=[100]),
        feature(102, "lane", [(0.0, 3.5, 0.0), (20.0, 3.5, 0.0)], type=lane.TYPE_BIKE_LANE,
                right_neighbors=[{"feature_id": 100}, {"feature_id": 101}]),
        feature(103, "road_line", [(0.0, 1.75, 0.0), (20.0, 1.75, 0.0)], type=line.TYPE_SOLID_DOUBLE_YELLOW),
        feature(104, "road_edge", [(-5.0, -2.0, 0.0), (25.0, -2.0, 0.0)], type=edge.TYPE_ROAD_EDGE_BOUNDARY),
        feature(105, "stop_sign", lane=[100, 102], position=point(19.0, -1.5, 0.0)),
        feature(106, "crosswalk", [(12.0, -2.0, 0.0), (14.0, -2.0, 0.0), (14.0, 5.0, 0.0), (12.0, 5.0, 0.0)]),
        feature(107, "speed_bump", [(5.0, -1.0, 0.0), (6.0, -1.0, 0.0), (6.0, 1.0, 0.0)]),
        feature(108, "driveway", [(2.0, -2.0, 0.0), (4.0, -2.0, 0.0), (4.0, -6.0, 0.0), (2.0, -6.0, 0.0)]),
        feature(109),  # no data: kept as MapType.UNSET with no points
    ]


def two_signal_lanes(num_steps: int, late_lane_from: int = 30) -> list[list[LaneSignal]]:
    """Lane 100: GO then STOP from step 50; lane 101: appears only from ``late_lane_from`` (CAUTION)."""
    return [[(100, _SIGNAL.LANE_STATE_GO if t < 50 else _SIGNAL.LANE_STATE_STOP, (19.5, 0.0, 1.0))]
            + ([(101, _SIGNAL.LANE_STATE_CAUTION, (20.0, 0.5, 1.0))] if t >= late_lane_from else [])
            for t in range(num_steps)]


def full_scenario(scenario_id: str = "a1b2c3d4e5f60001", num_steps: int = NUM_STEPS) -> scenario_pb2.Scenario:
    """Five tracks in this order (index: id, type, validity):

    0: 7 vehicle, all steps (the SDC); 1: 8 pedestrian, invalid at steps 3 and 40; 2: 9 cyclist, appears at
    step 20 (not a sim agent); 3: 11 vehicle, appears at step 5, in tracks_to_predict; 4: 12 other, valid only at
    steps 0..8 (gone before "now": not a sim agent). tracks_to_predict = [1, 3]; SDC = 0. Every map feature type,
    lane links, a stop sign, and signals of which one appears late.
    """
    steps = range(num_steps)
    t = scenario_pb2.Track
    tracks = [
        make_track(7, t.TYPE_VEHICLE, num_steps, steps, 0.0, 0.0, speed=8.0),
        make_track(8, t.TYPE_PEDESTRIAN, num_steps, set(steps) - {3, 40}, 13.0, -1.0, speed=1.2, heading=math.pi / 2,
                   size=(0.8, 0.8, 1.8)),
        make_track(9, t.TYPE_CYCLIST, num_steps, range(20, num_steps), 0.0, 3.5, speed=4.0, size=(1.8, 0.7, 1.7)),
        make_track(11, t.TYPE_VEHICLE, num_steps, range(5, num_steps), -10.0, 0.2),
        make_track(12, t.TYPE_OTHER, num_steps, range(0, 9), 3.0, -4.0, speed=0.0),
    ]
    return build_scenario(scenario_id, num_steps=num_steps, tracks=tracks, features=every_feature_map(),
                          signals=two_signal_lanes(num_steps, late_lane_from=min(30, max(num_steps - 3, 0))),
                          tracks_to_predict=[1, (3, scenario_pb2.RequiredPrediction.LEVEL_1)],
                          objects_of_interest=[7, 11])


def history_only_scenario(scenario_id: str = "a1b2c3d4e5f60002") -> scenario_pb2.Scenario:
    """The test split's shape: 11 steps (history + now), no future; same tracks and map as ``full_scenario``."""
    return full_scenario(scenario_id, num_steps=CURRENT + 1)


def minimal_scenario(scenario_id: str, num_steps: int = NUM_STEPS, num_tracks: int = 2) -> scenario_pb2.Scenario:
    """Small valid scenario (vehicles valid everywhere, one lane, no signals) for I/O tests."""
    tracks = [make_track(i + 1, scenario_pb2.Track.TYPE_VEHICLE, num_steps, range(num_steps), 0.0, 4.0 * i)
              for i in range(num_tracks)]
    return build_scenario(scenario_id, num_steps=num_steps, tracks=tracks,
                          features=[feature(1, "lane", [(0.0, 0.0, 0.0), (30.0, 0.0, 0.0)])])


# --- the runner's road -------------------------------------------------------------------------------------------

def two_lane_scenario(scenario_id: str, num_agents: int = 4, num_steps: int = NUM_STEPS, seed: int = 0,
                      future_sentinel: bool = False) -> scenario_pb2.Scenario:
    """A straight two-lane road with road edges, one signal-controlled lane (red from step 60), ``num_agents``
    vehicles driving along +x at a known constant velocity, plus one object invalid at step 10 (not a sim agent);
    sim agent 1's logged future has gaps (for the log-replay fill). ``future_sentinel``: every future x is
    ``FUTURE_SENTINEL``, so a test can prove that a policy never sees it."""
    rng = np.random.default_rng(seed)
    placeholder = {"center_x": 0.0, "center_y": 0.0, "center_z": 0.0, "heading": 0.0, "velocity_x": -1,
                   "velocity_y": -1, "length": -1, "width": -1, "height": -1, "valid": False}
    tracks = []
    for i in range(num_agents + 1):  # the last track is invalid at step 10
        speed = 5.0 + float(rng.uniform(0, 5))
        y0 = 4.0 * (i % 2)
        states = []
        for t in range(num_steps):
            valid = t < 5 if i == num_agents else not (i == 1 and t in (50, 51, 90))  # vanished / future gaps
            x = FUTURE_SENTINEL if future_sentinel and t > CURRENT else -50.0 + 10 * i + speed * 0.1 * t
            states.append({"center_x": x, "center_y": y0, "center_z": 0.5, "heading": 0.0, "velocity_x": speed,
                           "velocity_y": 0.0, "length": 4.5, "width": 2.0, "height": 1.6, "valid": True}
                          if valid else placeholder)
        tracks.append(track(100 + i, scenario_pb2.Track.TYPE_VEHICLE, states))
    xs = [float(x) for x in np.arange(-100.0, 201.0, 10.0)]
    lanes = [feature(fid, "lane", [(x, y) for x in xs], type=map_pb2.LaneCenter.TYPE_SURFACE_STREET,
                     speed_limit_mph=25.0) for fid, y in ((1, 0.0), (2, 4.0))]
    edges = [feature(fid, "road_edge", [(x, y) for x in xs], type=map_pb2.RoadEdge.TYPE_ROAD_EDGE_BOUNDARY)
             for fid, y in ((3, -2.0), (4, 6.0))]
    signals = [[(1, _SIGNAL.LANE_STATE_GO if t < 60 else _SIGNAL.LANE_STATE_STOP, (150.0, 0.0, 0.0))]
               for t in range(num_steps)]
    return build_scenario(scenario_id, num_steps=num_steps, tracks=tracks, features=lanes + edges, signals=signals,
                          tracks_to_predict=[1, 2], rounded_timestamps=False)


# --- the official metric's road ----------------------------------------------------------------------------------

def scoring_scenario(scenario_id: str, seed: int = 0, n_agents: int = 4, with_signals: bool = True,
                     surface_street_lanes: bool = True, road_length: float = 200.0,
                     signal_steps: int = NUM_STEPS) -> scenario_pb2.Scenario:
    """A straight two-lane road along +x with road edges at y = +-4 m and ``n_agents`` vehicles on it.

    Agent 0 is the SDC; agents 1 and 2 are ``tracks_to_predict``. Speeds and lateral offsets vary with the seed;
    the last agent has invalid steps late in the log (exercises validity masks). With ``with_signals`` a light on
    lane 1 turns red at step 40 with its stop point at x = 120 m. ``signal_steps`` < 91 keeps only that many
    dynamic map states - a shape the official red-light feature crashes on (the traffic-light guard's case).
    """
    rng = np.random.default_rng(seed)
    lane_type = map_pb2.LaneCenter.TYPE_SURFACE_STREET if surface_street_lanes else map_pb2.LaneCenter.TYPE_FREEWAY
    xs = np.linspace(0.0, road_length, 21)
    features = [feature(lane_id, "lane", [(x, y) for x in xs], type=lane_type, speed_limit_mph=30.0)
                for lane_id, y in ((1, -2.0), (2, 2.0))]
    features += [feature(edge_id, "road_edge", [(x, y) for x in (xs if y < 0 else xs[::-1])],  # road on the left
                         type=map_pb2.RoadEdge.TYPE_ROAD_EDGE_BOUNDARY) for edge_id, y in ((10, -4.0), (11, 4.0))]
    features.append(feature(20, "crosswalk", [(150, -4), (153, -4), (153, 4), (150, 4)]))
    tracks = []
    for i in range(n_agents):
        lane_y = -2.0 if i % 2 == 0 else 2.0
        speed = float(rng.uniform(6.0, 11.0))
        x0 = 10.0 + 14.0 * i + float(rng.uniform(-1.0, 1.0))
        y0 = lane_y + float(rng.uniform(-0.3, 0.3))
        accel = float(rng.uniform(-0.4, 0.4))
        states = []
        for t in range(NUM_STEPS):
            tt = t * STEP_S
            v = max(speed + accel * tt, 0.5)
            heading = math.atan2(0.15 * 0.3 * math.cos(0.3 * tt + i), v)
            states.append({"center_x": x0 + speed * tt + 0.5 * accel * tt * tt,
                           "center_y": y0 + 0.15 * math.sin(0.3 * tt + i), "center_z": 0.0, "length": 4.5,
                           "width": 2.0, "height": 1.6, "heading": heading, "velocity_x": v * math.cos(heading),
                           "velocity_y": v * math.sin(heading), "valid": not (i == n_agents - 1 and t > 70)})
        tracks.append(track(100 + i, scenario_pb2.Track.TYPE_VEHICLE, states))
    signals = [[(1, _SIGNAL.LANE_STATE_GO if t < 40 else _SIGNAL.LANE_STATE_STOP, (120.0, -2.0))]
               if with_signals else [] for t in range(signal_steps)]
    return build_scenario(scenario_id, tracks=tracks, features=features, signals=signals,
                          tracks_to_predict=[idx for idx in (1, 2) if idx < n_agents])


# --- the fast metric's parity scenes -----------------------------------------------------------------------------

def _parity_map(road_edges: bool, lanes: bool, island_longest: bool) -> list[map_pb2.MapFeature]:
    features = []
    if lanes:  # lanes of different lengths: the official padding adds phantom segments
        for lane_id, y, step, kind in ((1, -3.0, 10.0, 2), (2, 3.0, 7.0, 2), (3, 9.0, 20.0, 1)):
            pts = [(x, y + 0.4 * math.sin(x / 25.0)) for x in np.arange(-20.0, 200.0 + 1e-6, step)]
            features.append(feature(lane_id, "lane", pts[::-1] if y > 0 else pts, type=kind))
    if road_edges:
        xs = np.arange(-20.0, 200.0 + 1e-6, 12.0 if island_longest else 4.0)
        lower = [(x, -6.5 + 0.8 * math.sin(x / 12.0)) for x in xs]
        upper = [(x, 6.5 + 0.8 * math.cos(x / 15.0)) for x in xs][::-1]
        for fid, pts in ((100, lower), (101, upper)):  # curved edges: convex and concave corners
            features.append(feature(fid, "road_edge", [(px, py, 0.02 * px) for px, py in pts],
                                    type=map_pb2.RoadEdge.TYPE_ROAD_EDGE_BOUNDARY))
        # A cyclic island (clockwise: the road is outside it), closed within 1 m.
        ang = -np.linspace(0.0, 2 * math.pi, 40 if island_longest else 12, endpoint=False) + 0.05
        island = [(110 + 4 * math.cos(a), 12 + 3 * math.sin(a), 2.2) for a in ang]
        island.append((110 + 4 * math.cos(ang[0]) + 0.3, 12 + 3 * math.sin(ang[0]), 2.2))
        features.append(feature(102, "road_edge", island))
        # An overpass edge 8 m up, crossing the road (z x 3 keeps it away from ground-level agents).
        features.append(feature(103, "road_edge", [(70, -25, 8), (71, 0, 8), (70, 25, 8)]))
        features.append(feature(104, "road_edge", [(0, 30, 0)]))  # one point: skipped by the official tensoriser
    return features


def _parity_signals() -> list[list[LaneSignal]]:
    """A red light on lane 1, a signal on a lane that is not in the map (missing at some steps), lane 2 from 40."""
    steps = []
    for t in range(NUM_STEPS):
        lanes = [(1, 6 if t < 25 else (5 if t < 30 else 4), (80.0, -3.0 + 0.4 * math.sin(80.0 / 25.0)))]
        if t % 7 != 3:
            lanes.append((77, 4, (60.0, 3.0)))
        if t >= 40:
            lanes.append((2, 1, (95.0, 3.0)))
        steps.append(lanes)
    return steps


def parity_scenario(seed: int = 0, n_agents: int = 6, road_edges: bool = True, lanes: bool = True,
                    signals: bool = True, island_longest: bool = False, scenario_id: str | None = None
                    ) -> scenario_pb2.Scenario:
    """Geometry for every branch of the official features (curved road edges with convex and concave corners, a
    cyclic island, an overpass edge at another altitude, lanes of different lengths, a red light and a signal on an
    unknown lane), vehicles both ways, a pedestrian (agent 4), agents invalid at some steps and one that appears
    after "now" (agent 6: not a sim agent)."""
    rng = np.random.default_rng(seed)
    tracks = []
    for i in range(n_agents):
        kind = 2 if i == 4 else 1
        forward = i % 3 != 2
        lane_y = -3.0 if forward else 3.0
        x0 = 30.0 + 9.0 * i + rng.uniform(-2, 2)
        speed = (rng.uniform(6, 13) if kind == 1 else rng.uniform(1, 1.8)) * (1 if forward else -1)
        y0 = lane_y + rng.uniform(-0.6, 0.6) + (4.5 if kind == 2 else 0.0)
        length, width = (rng.uniform(4.2, 5.2), rng.uniform(1.8, 2.1)) if kind == 1 else (0.8, 0.8)
        wob = rng.uniform(0.0, 0.3)
        states = []
        for t in range(NUM_STEPS):
            tt = t * STEP_S
            x = x0 + speed * tt + 0.05 * rng.normal()
            y = y0 + wob * math.sin(tt) + 0.03 * rng.normal()
            valid = not ((i == 3 and 50 <= t < 58) or (i == 5 and 3 <= t < 6) or (i == 6 and t <= CURRENT))
            states.append({"center_x": x if valid else -1.0, "center_y": y if valid else -1.0,
                           "center_z": (0.02 * x + 0.8) if valid else -1.0,
                           "heading": math.atan2(wob * math.cos(tt), speed) if valid else -1.0,
                           "valid": valid, "length": length + 0.02 * rng.normal(), "width": width, "height": 1.6,
                           "velocity_x": speed, "velocity_y": 0.0})
        tracks.append(track(1000 + 7 * i, kind, states))
    return build_scenario(scenario_id or f"fast-{seed}", tracks=tracks,
                          features=_parity_map(road_edges, lanes, island_longest),
                          signals=_parity_signals() if signals else (),
                          tracks_to_predict=[idx for idx in (1, 2, 3, 4) if idx < n_agents])
