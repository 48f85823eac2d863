"""The one atomic-write helper: a streamed output appears whole or not at all."""

from __future__ import annotations

import pytest

from niva.atomic import AtomicFile, remove_stale_temps, temp_path


@pytest.mark.parametrize("fsync", [False, True])
def test_atomic_file_appears_only_when_committed(tmp_path, fsync):
    target = tmp_path / "sub" / "out.bin"
    with AtomicFile(target, fsync=fsync) as sink:
        sink.file.write(b"part one, ")
        assert not target.exists() and temp_path(target).exists()  # hidden temp beside it until the end
        sink.file.write(b"part two")
    assert target.read_bytes() == b"part one, part two"
    assert list(target.parent.iterdir()) == [target]


def test_atomic_file_leaves_nothing_when_the_writer_fails(tmp_path):
    target = tmp_path / "out.bin"
    target.write_bytes(b"previous")
    with pytest.raises(RuntimeError):
        with AtomicFile(target) as sink:
            sink.file.write(b"half")
            raise RuntimeError("writer died")
    assert target.read_bytes() == b"previous"  # the old file is untouched
    assert list(tmp_path.iterdir()) == [target]


def test_a_killed_writers_temp_is_recognised_as_stale(tmp_path):
    stale = temp_path(tmp_path / "shard.nsc")
    stale.write_bytes(b"partial")
    (tmp_path / "shard.nsc").write_bytes(b"whole")
    assert remove_stale_temps(tmp_path, ".nsc") == [stale]
    assert [p.name for p in tmp_path.iterdir()] == ["shard.nsc"]
