"""Shards of test scenarios (the scenes themselves are built in ``scenario_builder``).

``write_shard()`` writes protos as one TFRecord shard (plain or GZIP), as WOMD ships them.
"""

from __future__ import annotations

from pathlib import Path

from niva.data.tfrecord import write_records


def write_shard(path: str | Path, scenarios, compress: bool = False) -> Path:
    """Write scenarios as one TFRecord shard; returns the path."""
    write_records(path, [s.SerializeToString() for s in scenarios], compress=compress)
    return Path(path)
