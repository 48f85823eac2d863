"""Atomic file writes (temp file in the same folder + ``os.replace``): a crash never leaves half a file.

The one helper for every output of the project (reports, checkpoints, manifests, caches, sidecars).
"""

from __future__ import annotations

import os
import re
import socket
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

# Unique per writer even when workers on several machines write into one shared folder (pids repeat across hosts).
HOST_TAG = re.sub(r"[^A-Za-z0-9_-]", "_", socket.gethostname() or "host")[:40]


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    return atomic_write_with(path, lambda tmp: tmp.write_bytes(data))


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


def temp_path(path: Path) -> Path:
    """The hidden temp file beside ``path`` that a writer fills before the rename (the suffix stays last, so writers
    that infer a format from it, like ``fig.savefig``, still do)."""
    return path.with_name(f".{path.stem}.tmp{os.getpid()}-{HOST_TAG}{path.suffix}")


def atomic_write_with(path: str | os.PathLike, writer: Callable[[Path], object]) -> Path:
    """Call ``writer(tmp_path)`` (e.g. ``df.to_parquet``, ``fig.savefig``), then rename onto ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(path)
    try:
        writer(tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


class AtomicFile:
    """A binary file streamed into :func:`temp_path` and renamed onto ``path`` by :meth:`commit`, for outputs written
    piece by piece (TFRecord shards, cache files, archives) that :func:`atomic_write_with` cannot take in one call.

    As a context manager it commits when the block ends normally and deletes the temp file when it raises.
    ``fsync=True`` flushes the data to disk before the rename, so a power loss cannot leave a renamed but empty file.
    """

    def __init__(self, path: str | os.PathLike, *, fsync: bool = False):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.tmp = temp_path(self.path)
        self.fsync = fsync
        self.file: BinaryIO = open(self.tmp, "wb")

    def commit(self) -> Path:
        try:
            self.file.flush()
            if self.fsync:
                os.fsync(self.file.fileno())
            self.file.close()
            os.replace(self.tmp, self.path)
        except BaseException:
            self.abort()
            raise
        return self.path

    def abort(self) -> None:
        if not self.file.closed:
            self.file.close()
        self.tmp.unlink(missing_ok=True)

    def __enter__(self) -> "AtomicFile":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.abort()


def remove_stale_temps(folder: str | os.PathLike, suffix: str = "") -> list[Path]:
    """Delete the temp files :func:`atomic_write_with` and :class:`AtomicFile` leave behind when their process is
    killed mid-write (``.<stem>.tmp<pid>-<host><suffix>``: hidden, so no reader ever takes one for an output). Call
    it only where no writer of this folder is running (before a job's workers start, or after they all finished).
    Returns them."""
    removed = []
    root = Path(folder)
    if not root.is_dir():
        return removed
    for stale in root.glob(f".*.tmp*{suffix}"):
        try:
            stale.unlink()
            removed.append(stale)
        except FileNotFoundError:
            pass
    return removed
