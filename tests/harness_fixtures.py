"""Shards, submission metadata and a rolled-out test split for the harness tests (scenes: ``two_lane_scenario``).

``setup`` is a module-scoped fixture shared by the packaging, archive-damage and fuzz tests: import it into a test
module and each module gets its own 4-scenario history-only split with its constant-velocity rollouts.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from data_fixtures import write_shard
from scenario_builder import history_only, two_lane_scenario

from niva.jobs.rollout_writer import run_rollouts
from niva.wosac.submission import list_rollout_files
from niva.wosac.submission_metadata import SubmissionMetadata

META = SubmissionMetadata(
    account_name="me@lab.org", unique_method_name="cv-test", authors=("A. Author",), affiliation="Lab",
    description="test", method_link="https://example.org/x", num_model_parameters="0", uses_lidar_data=False,
    uses_camera_data=False, uses_public_model_pretraining=False,
    acknowledge_complies_with_closed_loop_requirement=True,
)


def rollout_bytes(out_dir: Path) -> dict[str, bytes]:
    """``{file name: bytes}`` of a run's rollout files (``out_dir/rollouts``), to compare runs byte for byte."""
    return {p.name: p.read_bytes() for p in list_rollout_files(out_dir / "rollouts")}


def write_shards(root: Path, num_shards: int = 2, per_shard: int = 3, num_steps: int = 91,
                 split: str = "validation", **kwargs) -> list[Path]:
    """``root/<split>.tfrecord-0000i-of-0000n`` shards of fixture scenarios (ids ``s<shard>_<k>``)."""
    root.mkdir(parents=True, exist_ok=True)
    paths = []
    for s in range(num_shards):
        protos = [two_lane_scenario(f"s{s}_{k}", num_agents=3 + (k % 3), num_steps=num_steps, seed=10 * s + k,
                                    **kwargs) for k in range(per_shard)]
        paths.append(write_shard(root / f"{split}.tfrecord-{s:05d}-of-{num_shards:05d}", protos))
    return paths


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """A 4-scenario history-only test split and its constant-velocity rollouts."""
    root = tmp_path_factory.mktemp("sub")
    test = root / "testing"
    protos = [history_only(two_lane_scenario(f"t{k}", num_agents=2 + k, seed=k)) for k in range(4)]
    write_shard(test / "testing.tfrecord-00000-of-00001", protos)
    run_rollouts("constant-velocity", str(test / "*"), root / "cv", progress=False)
    files = list_rollout_files(root / "cv" / "rollouts")
    return root, str(test / "*"), files
