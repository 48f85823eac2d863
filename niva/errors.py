"""The one convention for errors a user can fix (bad input, a missing file, a wrong option).

Library code raises a subclass of :class:`NivaError` (or ``FileNotFoundError``) with a message that names the file,
scenario or field and says what to do. The CLI (:mod:`niva.cli`) prints that message as one line and exits with
:data:`USER_ERROR_EXIT`; ``niva --debug ...`` shows the traceback instead. Anything else is a bug and keeps its
traceback. The classes keep their builtin bases (``ValueError``, ``RuntimeError``) so callers that catch those
still work.
"""

from __future__ import annotations

USER_ERROR_EXIT = 2


class NivaError(Exception):
    """Base of every known, user-fixable error: its ``str()`` is the one line the CLI prints."""


class JobFailed(Exception):
    """A job stopped on a verdict of its own (a stage's error, with the stage named; an interrupted run that a rerun
    resumes): the CLI prints ``niva COMMAND: <message>`` and exits with ``exit_code``, with or without ``--debug``.

    Why apart from :class:`NivaError`: these keep the message and exit code (2, or 3 for a resumable interruption)
    each command has always given them, where a ``NivaError`` reaching the CLI reads ``error: ...`` and exits 2.
    """

    def __init__(self, message: str, exit_code: int = USER_ERROR_EXIT):
        super().__init__(message)
        self.exit_code = exit_code


def one_line(exc: BaseException) -> str:
    """The message of ``exc`` on one line (a ``KeyError`` without its quotes, inner newlines joined)."""
    text = exc.args[0] if isinstance(exc, KeyError) and len(exc.args) == 1 else str(exc)
    text = " ".join(str(text).split())
    return text or type(exc).__name__
