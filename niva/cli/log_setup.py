"""How the ``niva`` command shows the library's log messages (the library only logs; this is the one place that
decides where the messages go).

Why a plain format on stderr: the messages the jobs log at INFO (``no synthetic validation data ...: generating it``,
``style direction: ...``) are lines a user reads, so they look as they did when they were printed: the bare text, no
logger name or level. The level comes from the global flags before the command: ``niva --quiet COMMAND`` shows
warnings and errors only, ``niva -v COMMAND`` adds DEBUG. (A command's own ``--quiet``, after its name, still means
"no progress bars".)
"""

from __future__ import annotations

import logging
import sys

# Global flags, given before the command name -> the level of the ``niva`` loggers.
LEVEL_FLAGS: dict[str, int] = {"--quiet": logging.WARNING, "-v": logging.DEBUG, "--verbose": logging.DEBUG}
DEFAULT_LEVEL = logging.INFO


class _StderrHandler(logging.StreamHandler):
    """Writes to the ``sys.stderr`` of the moment (as :data:`logging.lastResort` does), so a redirected or
    captured stderr receives the messages too."""

    def __init__(self) -> None:
        super().__init__(sys.stderr)

    def emit(self, record: logging.LogRecord) -> None:
        self.stream = sys.stderr
        super().emit(record)


def split_level_flags(argv: list[str]) -> tuple[int, list[str]]:
    """``(level, rest)``: the level set by the global flags at the start of ``argv`` (the last one wins) and the
    command line after them."""
    level, k = DEFAULT_LEVEL, 0
    while k < len(argv) and argv[k] in LEVEL_FLAGS:
        level = LEVEL_FLAGS[argv[k]]
        k += 1
    return level, argv[k:]


def configure_logging(level: int = DEFAULT_LEVEL) -> None:
    """Show the ``niva.*`` messages of ``level`` and above on stderr, as bare text. Called once per command (again
    replaces the level, never adds a second handler). Where logging is already configured (a root handler: an
    application embedding niva, pytest) its handlers are used and only the level is set."""
    logger = logging.getLogger("niva")
    logger.setLevel(level)
    if logging.getLogger().handlers or any(isinstance(h, _StderrHandler) for h in logger.handlers):
        return
    handler = _StderrHandler()
    handler.setFormatter(logging.Formatter("%(message)s"))
    logger.addHandler(handler)
