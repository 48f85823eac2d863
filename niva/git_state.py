"""The git commit the running code comes from: the one lookup behind every provenance record (training summaries and
checkpoints, metric reports, ablation rows, benchmark results), so they all mean the same by "commit" and "dirty".

A base-layer module (no imports from ``niva``): any layer may call it.
"""

from __future__ import annotations

import os
import subprocess
from dataclasses import dataclass
from pathlib import Path

_PACKAGE_DIR = Path(__file__).resolve().parent


@dataclass(frozen=True)
class GitState:
    commit: str | None  # HEAD; None outside a git checkout (an installed wheel) or without git
    dirty: bool | None  # tracked files differ from HEAD (untracked files do not count); None when unknown

    @property
    def label(self) -> str | None:
        """``<sha>`` or ``<sha>+dirty``: the one-string form reports carry (None when the commit is unknown)."""
        if self.commit is None:
            return None
        return self.commit + ("+dirty" if self.dirty else "")

    def as_dict(self) -> dict[str, str | bool | None]:
        return {"commit": self.commit, "dirty": self.dirty}


def git_state(start: str | os.PathLike | None = None) -> GitState:
    """HEAD and whether the tree has changes, of the repository holding ``start`` (default: this package's source)."""
    where = str(Path(start) if start else _PACKAGE_DIR)
    try:
        head = subprocess.run(["git", "-C", where, "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return GitState(None, None)
    try:
        status = subprocess.run(["git", "-C", where, "status", "--porcelain", "--untracked-files=no"],
                                capture_output=True, text=True, timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return GitState(head, None)
    return GitState(head, bool(status))
