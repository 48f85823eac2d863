"""The console echo the CLI hands to job functions: their lines on stdout, failures on stderr (``niva.jobs.echo``)."""

from __future__ import annotations

import sys

from niva.jobs.echo import Echo


def _say(text: str) -> None:
    print(text, flush=True)


def _warn(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


CONSOLE = Echo(say=_say, warn=_warn)
