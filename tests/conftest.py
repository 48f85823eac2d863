"""The suite's layout: test files sit in folders that mirror ``niva/`` (``base/`` for the top-level modules, then
``data/``, ``model/``, ``sim/``, ``wosac/``, ``jobs/``, ``cli/``; ``bench/`` for the scripts of ``bench/``); the
shared fixture modules (``scenario_builder``, ``*_fixtures``) sit here and are imported by their plain names, so
``tests/`` goes on ``sys.path`` (spawned worker processes inherit it). The folders have no ``__init__.py``: test
file names stay unique across them.
"""

from __future__ import annotations

import sys
from pathlib import Path

TESTS = str(Path(__file__).resolve().parent)
if TESTS not in sys.path:
    sys.path.insert(0, TESTS)
