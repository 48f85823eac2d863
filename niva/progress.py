"""The one way the jobs make a progress bar: tqdm, but sparse when the output is not a terminal.

Why: in a terminal tqdm redraws one line in place; in a CI or cluster log file every redraw is kept, so a
``make eval-val`` log filled up with tens of kB of progress bars. Writing to a file, pipe or captured stream, a bar
here updates at most every :data:`LOG_INTERVAL_S` seconds (plus its first and last state), and stays a one-line
live bar on a terminal.
"""

from __future__ import annotations

import sys
from collections.abc import Iterable
from typing import IO, Any

LOG_INTERVAL_S = 30.0  # seconds between two updates of a bar written to a log file


def _is_terminal(stream: IO[str] | None) -> bool:
    isatty = getattr(stream, "isatty", None)
    try:
        return bool(isatty and isatty())
    except (ValueError, OSError):  # a closed or detached stream
        return False


def progress_bar(iterable: Iterable[Any] | None = None, **kwargs: Any):
    """``tqdm(iterable, **kwargs)`` (``disable``, ``total``, ``desc``, ... pass through unchanged), updating every
    :data:`LOG_INTERVAL_S` seconds at most when its stream (``file``, default ``sys.stderr``) is not a terminal,
    unless the caller sets ``mininterval`` itself."""
    from tqdm import tqdm  # only when a bar is made: `niva --help` imports no tqdm

    if not _is_terminal(kwargs.get("file") or sys.stderr):
        kwargs.setdefault("mininterval", LOG_INTERVAL_S)
        # tqdm's monitor thread forces a redraw every `maxinterval` seconds: no more often than the above
        kwargs.setdefault("maxinterval", kwargs["mininterval"])
    return tqdm(iterable, **kwargs)
