"""Data-layer throughput on a WOMD-sized scenario: parse, convert, resample, cache write and cache read.

No target to meet: it says how long preprocessing the real WOMD takes on a given machine (times per scenario,
best of several repeats, single process). The scenario is built to the size of a typical WOMD scenario
(83 tracks x 91 steps, 400 map polylines / 32,000 points, 2 signal lanes).

    .venv/bin/python bench/bench_data.py [--repeats 20]
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from waymo_open_dataset.protos import scenario_pb2

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from scenario_builder import add_signals, make_track, two_signal_lanes  # noqa: E402

from niva.data.cache_file import ShardReader, ShardWriter  # noqa: E402
from niva.data.scenario import resample_polylines, scenario_from_proto  # noqa: E402


def womd_sized_scenario(seed: int = 0) -> scenario_pb2.Scenario:
    rng = np.random.default_rng(seed)
    sc = scenario_pb2.Scenario(scenario_id="bench", current_time_index=10, sdc_track_index=0)
    sc.timestamps_seconds.extend([t * 0.1 for t in range(91)])
    for i in range(83):
        valid = range(91) if i % 3 else range(30, 91)
        sc.tracks.append(make_track(i, 1, 91, valid, rng.uniform(-100, 100), rng.uniform(-100, 100)))
    for f in range(400):
        feature = sc.map_features.add(id=f)
        line = feature.lane.polyline if f < 250 else feature.road_edge.polyline
        x0, y0 = rng.uniform(-200, 200, 2)
        for k in range(80):
            line.add(x=x0 + 0.5 * k, y=y0 + math.sin(k / 10), z=0.0)
    add_signals(sc, two_signal_lanes(91))
    return sc


def best_ms(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1e3 * min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--spacing", type=float, default=1.0)
    args = parser.parse_args()
    proto = womd_sized_scenario()
    blob = proto.SerializeToString()
    arrays = scenario_from_proto(proto)
    resampled = arrays.replace(map=resample_polylines(arrays.map, args.spacing))
    rows = [
        ("parse Scenario proto", best_ms(lambda: scenario_pb2.Scenario.FromString(blob), args.repeats)),
        ("scenario_from_proto", best_ms(lambda: scenario_from_proto(proto), args.repeats)),
        (f"resample_polylines({args.spacing:g} m)", best_ms(lambda: resample_polylines(arrays.map, args.spacing),
                                                         args.repeats)),
    ]
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.nsc"
        writer = ShardWriter(path, {"map_spacing": args.spacing})
        rows.append(("cache write (per scenario)", best_ms(lambda: writer.add(resampled), args.repeats)))
        writer.close()
        reader = ShardReader(path)
        rows.append(("cache read (per scenario)", best_ms(lambda: reader[0], args.repeats)))
        size = path.stat().st_size / args.repeats
        reader.close()
    print(f"WOMD-sized scenario: proto {len(blob) / 1e6:.2f} MB, cache {size / 1e6:.2f} MB per scenario, "
          f"map points {len(arrays.map.points)} -> {len(resampled.map.points)}")
    print(f"{'step':<32}{'ms / scenario':>14}")
    for name, ms in rows:
        print(f"{name:<32}{ms:>14.2f}")
    per = sum(ms for name, ms in rows[:4])
    print(f"preprocess total {per:.1f} ms/scenario -> {per * 487_000 / 3.6e6:.1f} CPU-hours for 487k scenarios")


if __name__ == "__main__":
    main()
