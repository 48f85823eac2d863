"""The Dask executor against the local one, with real Dask processes (no mocks), all bound to 127.0.0.1.

- ``local:2`` (a LocalCluster): rollouts byte-identical to the local executor's, fast-engine metrics equal, a rerun
  resumes, nothing listens beyond the loopback interface;
- an external ``dask scheduler`` + two ``dask worker`` processes (one with ``GPU=1``, one with ``CPU=1``): a small
  ``niva eval-val`` (rollouts, fast scoring, official scoring of a sample) gives the local run's rollouts byte for
  byte and its metrics exactly, with the rollout tasks on the GPU worker and the scoring tasks on the CPU worker;
- SIGKILL of the worker process running a rollout task mid-job: the task is rerun elsewhere, the job completes with
  identical files, no partial file, no scenario written twice;
- SIGKILL of the scheduler mid-job: the job stops with ExecutorLost; after a restart the same call skips what was
  finished and completes with identical files.

Every process a test starts is stopped by its PID in the fixture's finalizer (also on failure).
"""

from __future__ import annotations

import filecmp
import json
import os
import signal
import threading
import time
from pathlib import Path

import pytest
from dask_fixtures import DeadlyConstantVelocity, Processes, SlowConstantVelocity, listening_addresses, wait_for_workers
from harness_fixtures import write_shards

from niva.executor import DaskExecutor, ExecutorError, ExecutorLost, make_executor, parse_resources
from niva.jobs.rollout_writer import run_rollouts
from niva.wosac.aggregate import METRIC_FIELDS
from niva.wosac.rollout_folder import TIMING_PARTS, read_timing, rollout_damage
from niva.wosac.scoring import score_dataset

LOOPBACK = {"127.0.0.1"}


@pytest.fixture
def procs(tmp_path):
    p = Processes(tmp_path / "procs")
    yield p
    p.close()


def _rollout_files(rollouts: Path) -> list[str]:
    return sorted(p.name for p in rollouts.glob("*.binproto") if not p.name.startswith((".", "_")))


def _same_rollouts(a: Path, b: Path) -> None:
    names = _rollout_files(a)
    assert names and names == _rollout_files(b)
    different = [n for n in names if not filecmp.cmp(a / n, b / n, shallow=False)]
    assert not different, f"rollout files differ: {different}"


def _no_partial_files(rollouts: Path) -> None:
    assert not list(rollouts.glob(".*")), f"temp files left: {list(rollouts.glob('.*'))}"
    timing = read_timing(rollouts)
    for name in _rollout_files(rollouts):
        sid = name[: -len(".binproto")]
        assert rollout_damage(rollouts / name, timing.get(sid), 2) is None, name


def _same_metrics(a: list[dict], b: list[dict]) -> None:
    ra, rb = {r["scenario_id"]: r for r in a}, {r["scenario_id"]: r for r in b}
    assert ra and ra.keys() == rb.keys()
    for sid in ra:
        for f in METRIC_FIELDS:
            x, y = ra[sid][f], rb[sid][f]
            assert x == y or (x != x and y != y), (sid, f, x, y)


def _timing_lines(rollouts: Path) -> dict[str, int]:
    counts: dict[str, int] = {}
    for part in [rollouts / "_timing.jsonl", *sorted((rollouts / TIMING_PARTS).glob("*.jsonl"))]:
        if part.exists():
            for line in part.read_text().splitlines():
                if line.strip():
                    sid = json.loads(line)["scenario_id"]
                    counts[sid] = counts.get(sid, 0) + 1
    return counts


def test_executor_options_are_checked():
    assert parse_resources("GPU=1, MEM=2e9") == {"GPU": 1.0, "MEM": 2e9}
    for bad in ("GPU", "GPU=0", "=1", "GPU=x"):
        with pytest.raises(ExecutorError):
            parse_resources(bad)
    with pytest.raises(ExecutorError, match="--scheduler"):
        make_executor("dask")
    with pytest.raises(ExecutorError, match="needs --executor dask"):
        make_executor("local", scheduler="tcp://127.0.0.1:1")
    for bad in ("localhost:8786", "local:0", "local:x"):
        with pytest.raises(ExecutorError):
            DaskExecutor(bad)
    assert not make_executor("local").distributed


def test_fast_engine_figures_do_not_depend_on_the_batching(tmp_path):
    """What lets a Dask job split the fast engine's batches over its workers without changing a bit."""
    from niva.data.womd import read_scenarios
    from niva.wosac.config import load_metrics_config
    from niva.wosac.fast import score_scenarios
    from niva.wosac.submission import read_scenario_rollouts

    data = [str(p) for p in write_shards(tmp_path / "data", num_shards=2, per_shard=3)]
    run_rollouts("constant-velocity", data, tmp_path / "run", num_rollouts=2, policy_kwargs={"noise_std": 0.5},
                 progress=False)
    scenarios = list(read_scenarios(data))
    rollouts = [read_scenario_rollouts(tmp_path / "run" / "rollouts" / f"{s.scenario_id}.binproto")
                for s in scenarios]
    config = load_metrics_config("2024")
    whole = score_scenarios(scenarios, rollouts, config)
    singles = [r for i in range(len(scenarios)) for r in score_scenarios(scenarios[i:i + 1], rollouts[i:i + 1], config)]
    chunks = [r for i in range(0, len(scenarios), 4)
              for r in score_scenarios(scenarios[i:i + 4], rollouts[i:i + 4], config)]
    _same_metrics(whole, singles)
    _same_metrics(whole, chunks)


def test_shards_are_split_into_tasks_by_record_offsets(tmp_path):
    """A distributed rollout task is up to N consecutive records of a shard, found from the framing alone; a GZIP
    shard stays whole; a max-scenarios limit is kept."""
    from niva.data.tfrecord import iter_records, scan_record_offsets, write_records
    from niva.data.womd import iter_checked_scenarios
    from niva.jobs.rollout_writer import PolicySpec, _ShardTask, split_shard_tasks

    plain = write_shards(tmp_path / "data", num_shards=1, per_shard=5)[0]
    gz = tmp_path / "gz" / "validation.tfrecord-00000-of-00001"
    gz.parent.mkdir()
    write_records(gz, list(iter_records(plain)), compress=True)
    assert scan_record_offsets(gz) is None and len(scan_record_offsets(plain)) == 5
    spec = PolicySpec(name="constant-velocity")
    tasks = [_ShardTask(str(path), limit, spec, "r", 2, 0, 8, False) for path, limit in ((plain, None), (gz, None),
                                                                                         (plain, 3))]
    parts = split_shard_tasks(tasks, 2)
    assert [(t.path == str(gz), t.start_index, t.limit) for t in parts] == [
        (False, 0, 2), (False, 2, 4), (False, 4, 5), (True, 0, None), (False, 0, 2), (False, 2, 3)]
    ids = []
    for t in parts[:3]:
        read = iter_checked_scenarios(t.path, start_offset=t.start_offset, start_index=t.start_index)
        ids.append([proto.scenario_id for index, proto, _ in read if index < t.limit])
    assert ids == [["s0_0", "s0_1"], ["s0_2", "s0_3"], ["s0_4"]]


def test_local_cluster_matches_the_local_executor(tmp_path):
    """local:2 against the default executor: rollouts byte-identical, fast metrics equal, reruns resume."""
    data = [str(p) for p in write_shards(tmp_path / "data", num_shards=3, per_shard=2)]
    kwargs = dict(num_rollouts=2, policy_kwargs={"noise_std": 0.3}, progress=False)  # seeded noise per scenario
    local = run_rollouts("constant-velocity", data, tmp_path / "local", **kwargs)
    local_scores = score_dataset(tmp_path / "local" / "rollouts", data, engine="fast", progress=False)
    with DaskExecutor("local:2") as ex:
        dask = run_rollouts("constant-velocity", data, tmp_path / "dask", executor=ex, **kwargs)
        split = run_rollouts("constant-velocity", data, tmp_path / "split", executor=ex, task_scenarios=1, **kwargs)
        pids = [os.getpid(), *(c.pid for c in __import__("psutil").Process().children(recursive=True))]
        assert listening_addresses(pids) <= LOOPBACK
        dask_scores = score_dataset(tmp_path / "dask" / "rollouts", data, engine="fast", progress=False, executor=ex)
        again = run_rollouts("constant-velocity", data, tmp_path / "dask", executor=ex, **kwargs)
        rescored = score_dataset(tmp_path / "dask" / "rollouts", data, engine="fast", progress=False, executor=ex)
    assert (local.simulated, dask.simulated, dask.failed) == (6, 6, [])
    assert dask.scenario_ids == local.scenario_ids
    _same_rollouts(tmp_path / "local" / "rollouts", tmp_path / "dask" / "rollouts")
    _same_rollouts(tmp_path / "local" / "rollouts", tmp_path / "split" / "rollouts")  # one scenario per task
    assert split.scenario_ids == local.scenario_ids
    _same_metrics(local_scores.records, dask_scores.records)
    assert not dask_scores.errors
    assert (again.simulated, again.skipped) == (0, 6)
    assert rescored.n_resumed == {"fast": 6}
    assert len(list((tmp_path / "dask" / "rollouts" / TIMING_PARTS).glob("*.jsonl"))) >= 1
    assert sorted(read_timing(tmp_path / "dask")) == sorted(local.scenario_ids)


def test_eval_val_on_an_external_cluster_matches_local(tmp_path, procs):
    """A small eval-val through a real scheduler and two workers, against the same job on the local executor.

    Rollout tasks need GPU=1 and go to the 'gpu' worker; scoring tasks need CPU=1 and go to the 'cpu' worker."""
    from niva.cli import main

    write_shards(tmp_path / "womd" / "validation", num_shards=2, per_shard=2)
    _, address = procs.start_scheduler()
    procs.start_worker(address, "gpu", resources="GPU=1")
    procs.start_worker(address, "cpu", resources="CPU=1")
    workers = wait_for_workers(address, 2)
    assert listening_addresses(procs.pids()) <= LOOPBACK
    pid_of = {w["name"]: w["pid"] for w in workers.values()}
    common = ["eval-val", "--womd", str(tmp_path / "womd"), "--policies", "constant-velocity", "--rollouts", "32",
              "--bootstrap", "100", "--no-progress"]
    assert main([*common, "--out", str(tmp_path / "local"), "--workers", "1"]) == 0
    assert main([*common, "--out", str(tmp_path / "dask"), "--executor", "dask", "--scheduler", address,
                 "--resources", "GPU=1", "--scoring-resources", "CPU=1"]) == 0
    a, b = tmp_path / "local" / "constant-velocity", tmp_path / "dask" / "constant-velocity"
    _same_rollouts(a / "rollouts", b / "rollouts")
    ma, mb = json.loads((a / "metrics.json").read_text()), json.loads((b / "metrics.json").read_text())
    for bucket in ("realism_meta_metric", "kinematic_metrics", "interactive_metrics", "map_based_metrics",
                   "min_ade", "simulated_collision_rate"):
        assert ma[bucket] == mb[bucket], bucket
    assert ma["parity"]["n_scenarios_compared"] == mb["parity"]["n_scenarios_compared"] == 2
    stores = {}
    for engine in ("fast", "official"):
        rows = [json.loads(line) for side in (a, b) for line in
                (side / "scoring" / f"{engine}-2024.jsonl").read_text().splitlines()]
        half = len(rows) // 2
        _same_metrics(rows[:half], rows[half:])
        stores[engine] = rows[half:]
    # resources: every rollout on the GPU worker, every scoring task on the CPU worker
    parts = list((b / "rollouts" / TIMING_PARTS).glob("*.jsonl"))
    assert [p.name.rsplit("-", 1)[1] for p in parts] == [f"{pid_of['gpu']}.jsonl"]
    assert {r["worker_pid"] for rows in stores.values() for r in rows} == {pid_of["cpu"]}
    assert (tmp_path / "dask" / "leaderboard.md").exists() and (b / "diagnose.json").exists()


def _run_in_thread(fn, *args, **kwargs):
    box: dict = {}

    def target():
        try:
            box["result"] = fn(*args, **kwargs)
        except BaseException as exc:  # noqa: BLE001 - handed to the test
            box["error"] = exc

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    return thread, box


def _wait_until(predicate, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise TimeoutError(what)
        time.sleep(0.05)


def test_a_killed_worker_task_is_rerun_and_the_job_is_identical(tmp_path, procs):
    """SIGKILL of the worker process that runs a rollout task, mid-task: the job completes, files identical."""
    from distributed import Client

    data = [str(p) for p in write_shards(tmp_path / "data", num_shards=3, per_shard=2)]
    reference = run_rollouts("constant-velocity", data, tmp_path / "ref", num_rollouts=2, progress=False)
    _, address = procs.start_scheduler()
    procs.start_worker(address, "a")
    procs.start_worker(address, "b")
    wait_for_workers(address, 2)
    rollouts = tmp_path / "dask" / "rollouts"
    with DaskExecutor(address) as ex:
        thread, box = _run_in_thread(run_rollouts, SlowConstantVelocity(delay=0.03), data, tmp_path / "dask",
                                     num_rollouts=2, batch_size=1, progress=False, executor=ex)
        with Client(address, timeout=30) as client:
            # mid-task: a first scenario of the job is written and a worker is busy with a shard
            _wait_until(lambda: _rollout_files(rollouts) and any(client.processing().values()), 60,
                        "no rollout task started")
            busy = [w for w, keys in client.processing().items() if keys][0]
            victim = client.run(os.getpid, workers=[busy])[busy]
            os.kill(victim, signal.SIGKILL)
            thread.join(timeout=120)
    assert not thread.is_alive(), "the job did not finish after the worker was killed"
    assert "error" not in box, box.get("error")
    summary = box["result"]
    assert summary.failed == [] and summary.simulated + summary.skipped == 6
    assert summary.scenario_ids == reference.scenario_ids
    _same_rollouts(tmp_path / "ref" / "rollouts", rollouts)
    _no_partial_files(rollouts)
    assert all(n <= 1 for n in _timing_lines(rollouts).values()), "a scenario was simulated twice"
    # the rest of the killed worker's shard was simulated by another worker process (the task was rerun)
    timing = read_timing(rollouts)
    shards = {rec["shard"] for rec in timing.values() if rec["pid"] == victim}
    for shard in shards:
        assert {rec["pid"] for rec in timing.values() if rec["shard"] == shard} - {victim}, shard


def test_a_task_that_kills_every_worker_is_a_clear_per_shard_error(tmp_path):
    """Bounded retries: after allowed-failures + 1 worker deaths the shard is reported, the other shards finish."""
    data = [str(p) for p in write_shards(tmp_path / "data", num_shards=3, per_shard=2)]
    with DaskExecutor("local:2") as ex:
        summary = run_rollouts(DeadlyConstantVelocity("s1_1"), data, tmp_path / "dask", num_rollouts=2,
                               batch_size=1, progress=False, executor=ex)
    assert len(summary.failed) == 1
    assert "validation.tfrecord-00001-of-00003" in summary.failed[0] and "died" in summary.failed[0]
    files = _rollout_files(tmp_path / "dask" / "rollouts")
    assert files == ["s0_0.binproto", "s0_1.binproto", "s1_0.binproto", "s2_0.binproto", "s2_1.binproto"]
    assert summary.scenario_ids == ["s0_0", "s0_1", "s2_0", "s2_1"]  # the failed shard reports none
    _no_partial_files(tmp_path / "dask" / "rollouts")


def test_a_restarted_scheduler_resumes_the_job(tmp_path, procs):
    """SIGKILL of the scheduler mid-job: ExecutorLost; after a restart the same call skips the finished scenarios."""
    data = [str(p) for p in write_shards(tmp_path / "data", num_shards=3, per_shard=2)]
    reference = run_rollouts("constant-velocity", data, tmp_path / "ref", num_rollouts=2, progress=False)
    reference_scores = score_dataset(tmp_path / "ref" / "rollouts", data, engine="fast", progress=False)
    scheduler, address = procs.start_scheduler()
    worker = procs.start_worker(address, "a")
    wait_for_workers(address, 1)
    rollouts = tmp_path / "dask" / "rollouts"
    policy = SlowConstantVelocity(delay=0.03)
    ex = DaskExecutor(address)
    try:
        thread, box = _run_in_thread(run_rollouts, policy, data, tmp_path / "dask", num_rollouts=2, batch_size=1,
                                     progress=False, executor=ex)
        _wait_until(lambda: len(_rollout_files(rollouts)) >= 1, 60, "no rollout written")
        procs.stop(scheduler, sig=signal.SIGKILL)
        thread.join(timeout=60)
        assert not thread.is_alive()
        assert isinstance(box.get("error"), ExecutorLost), box
        assert "rerun the same command to resume" in str(box["error"])
    finally:
        ex.close()
    procs.stop(worker)  # the old worker, still finishing its task, goes too: nothing of it runs on
    finished = _rollout_files(rollouts)
    assert 1 <= len(finished) < 6
    _, address = procs.start_scheduler()
    procs.start_worker(address, "b")
    wait_for_workers(address, 1)
    with DaskExecutor(address) as ex:
        summary = run_rollouts(policy, data, tmp_path / "dask", num_rollouts=2, batch_size=1, progress=False,
                               executor=ex)
        scores = score_dataset(rollouts, data, engine="fast", progress=False, executor=ex)
    assert summary.skipped == len(finished) and summary.simulated == 6 - len(finished) and not summary.failed
    _same_rollouts(tmp_path / "ref" / "rollouts", rollouts)
    _no_partial_files(rollouts)
    _same_metrics(reference_scores.records, scores.records)
    assert summary.scenario_ids == reference.scenario_ids


def test_ablation_cells_on_local_cluster_match_local(tmp_path):
    """A miniature neighbourhood job (tiny NIVA model, 2 steps): its cells through local:2 give the local figures
    exactly - NIVA's rollouts built by name from the checkpoint in the Dask workers."""
    import csv

    from ablation_fixtures import write_miniature_spec

    from niva.jobs.ablation import run_job
    from niva.jobs.ablation_spec import load_spec
    from niva.jobs.ablation_stages import RealStages

    spec_path = write_miniature_spec("neighbors", tmp_path)
    spec = load_spec(spec_path)
    local = run_job(spec, tmp_path / "reports" / "local", stages=RealStages(), progress=False)
    import shutil

    shutil.rmtree(tmp_path / "reports" / "_evals")  # jobs share evaluations: force this one onto the cluster
    with DaskExecutor("local:2") as ex:  # the same model (cached by its training inputs), evaluated on the cluster
        dask = run_job(spec, tmp_path / "reports" / "dask", stages=RealStages(executor=ex), progress=False)

    def rows(result):
        with open(result.out_dir / "results.csv", newline="") as fh:
            return {r["cell_key"]: r for r in csv.DictReader(fh)}

    a, b = rows(local), rows(dask)
    assert a.keys() == b.keys() and len(a) == 2
    for key in a:
        assert b[key]["status"] == "ok"
        for metric in ("realism_meta_metric", "min_ade", "kinematic_metrics", "interactive_metrics",
                       "map_based_metrics", "num_val_scenarios"):
            assert a[key][metric] == b[key][metric], (key, metric)
    for key in a:
        _same_rollouts(tmp_path / "reports" / "local" / "work" / key / "rollouts",
                       tmp_path / "reports" / "dask" / "work" / key / "rollouts")
        assert list((tmp_path / "reports" / "dask" / "work" / key / "rollouts" / TIMING_PARTS).glob("*.jsonl"))
