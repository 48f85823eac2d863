"""Seeded fuzzing of the three inputs users damage most: a data shard, a rollout file and a submission archive.

Each trial flips random bytes or truncates at a random offset (bounded count, fixed seeds) and asserts three
promises: never a traceback (every entry point returns an exit code), never a silent pass of a damaged
archive, and every intact record kept.
"""

from __future__ import annotations

import gzip
import json
import os
import random
import zlib
from pathlib import Path

import pytest
from harness_fixtures import META, setup, write_shards  # noqa: F401  (setup: the module-scoped rollouts fixture)
from scenario_builder import minimal_scenario

from niva.cli import main
from niva.data.tfrecord import encode_record
from niva.jobs.rollout_writer import run_rollouts
from niva.wosac.submission import list_rollout_files
from niva.wosac.submission_archive import package_submission
from niva.wosac.validate import validate_archive

IDS = [f"f{i}" for i in range(8)]
TRIALS = 40


def _damage(data: bytes, rng: random.Random, hot: list[int] | None = None) -> tuple[bytes, list[int], int | None]:
    """(damaged bytes, flipped offsets, truncation offset): either 1-3 byte flips or a cut. ``hot``: offsets
    (e.g. record headers) that get a third of the flips, so rare but severe damage is tried too."""
    if rng.random() < 0.5:
        cut = rng.randrange(0, len(data))
        return data[:cut], [], cut
    out = bytearray(data)
    offsets = sorted({rng.choice(hot) if hot and rng.random() < 1 / 3 else rng.randrange(len(data))
                      for _ in range(rng.randint(1, 3))})
    for o in offsets:
        out[o] ^= rng.randrange(1, 256)
    return bytes(out), offsets, None


def _inspect_ids(path: Path, capsys) -> tuple[int, list[str]]:
    rc = main(["inspect", "--skip-corrupt", "--json", str(path)])
    out = capsys.readouterr().out
    return rc, [json.loads(line)["scenario_id"] for line in out.splitlines() if line.startswith("{")]


@pytest.mark.parametrize("seed", range(TRIALS))
def test_fuzzed_data_shard_keeps_every_intact_record(tmp_path, seed, capsys):
    rng = random.Random(seed)
    frames = [encode_record(minimal_scenario(sid).SerializeToString()) for sid in IDS]
    starts = [sum(len(f) for f in frames[:i]) for i in range(len(frames))]
    plain = b"".join(frames)
    headers = [start + k for start in starts for k in range(12)]  # length + its CRC
    damaged, flipped, cut = _damage(plain, rng, hot=headers)

    def hit(i: int) -> bool:  # is record i touched by the damage?
        lo, hi = starts[i], starts[i] + len(frames[i])
        return any(lo <= o < hi for o in flipped) or (cut is not None and cut < hi)

    path = tmp_path / "f.tfrecord"
    path.write_bytes(damaged)
    rc, ids = _inspect_ids(path, capsys)
    assert rc == 0
    assert ids == [sid for i, sid in enumerate(IDS) if not hit(i)], (flipped, cut)
    # without --skip-corrupt: one line and exit 2 whenever something is damaged, never a traceback
    rc = main(["inspect", "--json", str(path)])
    err = capsys.readouterr().err.strip().splitlines()
    if ids != IDS:
        assert rc == 2 and err and err[-1].startswith("niva inspect: error: ") and "--skip-corrupt" in err[-1]


@pytest.mark.parametrize("seed", range(12))
def test_fuzzed_gzip_shard_never_tracebacks(tmp_path, seed, capsys):
    rng = random.Random(1000 + seed)
    plain = b"".join(encode_record(minimal_scenario(sid).SerializeToString()) for sid in IDS)
    damaged, _, _ = _damage(gzip.compress(plain, mtime=0), rng)
    path = tmp_path / "f.tfrecord.gz"
    path.write_bytes(damaged)
    rc, ids = _inspect_ids(path, capsys)
    assert rc in (0, 2)
    assert ids == [sid for sid in IDS if sid in ids]  # a subset, in order, nothing invented


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("fuzz_rollouts")
    write_shards(root / "data", num_shards=1, per_shard=3)
    data = str(root / "data" / "*.tfrecord-*")
    run_rollouts("constant-velocity", data, root / "ref", num_rollouts=2, progress=False, batch_size=2)
    return data, {p.name: p.read_bytes() for p in list_rollout_files(root / "ref" / "rollouts")}


@pytest.mark.parametrize("seed", range(8))
def test_fuzzed_rollout_file_is_redone_on_resume(tmp_path, finished_run, seed):
    data, reference = finished_run
    run_rollouts("constant-velocity", data, tmp_path, num_rollouts=2, progress=False, batch_size=2)
    rng = random.Random(2000 + seed)
    victim = tmp_path / "rollouts" / rng.choice(sorted(reference))
    damaged, _, _ = _damage(victim.read_bytes(), rng)
    victim.write_bytes(damaged)
    resumed = run_rollouts("constant-velocity", data, tmp_path, num_rollouts=2, progress=False, batch_size=2)
    assert resumed.damaged and str(victim) in resumed.damaged[0]
    assert {p.name: p.read_bytes() for p in list_rollout_files(tmp_path / "rollouts")} == reference


@pytest.fixture(scope="module")
def archive_bytes(setup, tmp_path_factory) -> tuple[bytes, str]:  # noqa: F811
    _, data, files = setup
    path = package_submission(files, tmp_path_factory.mktemp("fuzz_archive") / "a.tar.gz", META,
                              progress=False).archive
    return path.read_bytes(), data


def _same_content(damaged: bytes, original: bytes) -> bool:
    """True when only gzip header bytes that carry no content changed (mtime, XFL, OS: `gzip -t` passes too)."""
    try:
        return gzip.decompress(damaged) == gzip.decompress(original)
    except (OSError, EOFError, ValueError, zlib.error):
        return False


@pytest.mark.parametrize("seed", range(TRIALS))
def test_fuzzed_archive_never_passes_silently(tmp_path, archive_bytes, seed, capsys):
    original, data = archive_bytes
    damaged, _, _ = _damage(original, random.Random(3000 + seed))
    path = tmp_path / "a.tar.gz"
    path.write_bytes(damaged)
    report = validate_archive(path, data, progress=False)
    assert report.ok == _same_content(damaged, original), report.format()
    rc = main(["validate-submission", str(path), "--data", data, "--quiet"])
    assert rc == (0 if report.ok else 1)
    capsys.readouterr()
    os.remove(path)
