"""Atomic file writes (temp file in the same folder + ``os.replace``): a crash never leaves half a file.

The one helper for every output of the project (reports, checkpoints, manifests, caches, sidecars).
"""

from __future__ import annotations

import os
import re
import socket
from collections.abc import Callable
from pathlib import Path

# Unique per writer even when workers on several machines write into one shared folder (pids repeat across hosts).
HOST_TAG = re.sub(r"[^A-Za-z0-9_-]", "_", socket.gethostname() or "host")[:40]


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    return atomic_write_with(path, lambda tmp: tmp.write_bytes(data))


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_with(path: str | os.PathLike, writer: Callable[[Path], object]) -> Path:
    """Call ``writer(tmp_path)`` (e.g. ``df.to_parquet``, ``fig.savefig``), then rename onto ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}-{HOST_TAG}{path.suffix}")
    try:
        writer(tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def remove_stale_temps(folder: str | os.PathLike, suffix: str = "") -> list[Path]:
    """Delete the temp files :func:`atomic_write_with` leaves behind when its process is killed mid-write
    (``.<stem>.tmp<pid>-<host><suffix>``: hidden, so no reader ever takes one for an output). Call it only where no
    writer of this folder is running (before a job's workers start, or after they all finished). Returns them."""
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
