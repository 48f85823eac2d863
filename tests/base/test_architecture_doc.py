"""docs/ARCHITECTURE.md names every module of the package by its path, and every path it names exists: the one
place of each concept stays findable as modules move."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
DOC = (ROOT / "docs" / "ARCHITECTURE.md").read_text()


def test_every_module_is_named():
    modules = sorted(p.relative_to(ROOT).as_posix() for p in (ROOT / "niva").rglob("*.py") if p.name != "__init__.py")
    missing = [m for m in modules if m not in DOC]
    assert not missing, f"docs/ARCHITECTURE.md does not name: {', '.join(missing)}"


def test_every_named_module_exists():
    named = set(re.findall(r"niva/[A-Za-z0-9_/]+\.py", DOC))
    assert named
    gone = sorted(n for n in named if not (ROOT / n).exists())
    assert not gone, f"docs/ARCHITECTURE.md names modules that do not exist: {', '.join(gone)}"
