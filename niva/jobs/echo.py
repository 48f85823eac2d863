"""How a job function reports its progress lines: through the caller's ``Echo``, never ``print``.

Why: the CLI shows a job's stage notes on the console exactly as a user expects (results on stdout, failures on
stderr), while a notebook or another job calling the same function gets them through ``logging`` (``niva.jobs``)
and can silence or capture them. The CLI passes its console echo (``niva.cli.console.CONSOLE``)."""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

log = logging.getLogger("niva.jobs")


@dataclass(frozen=True)
class Echo:
    """``say``: a progress or result line; ``warn``: a failure line (the console puts it on stderr)."""

    say: Callable[[str], None] = log.info
    warn: Callable[[str], None] = log.warning


LOGGING = Echo()
