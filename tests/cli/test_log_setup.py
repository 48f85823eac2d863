"""The CLI's logging (``niva.cli.log_setup``): library messages as bare lines on stderr, ``--quiet`` / ``-v`` before the
command set the level, third-party INFO stays hidden."""

from __future__ import annotations

import logging
import subprocess
import sys

import pytest

from niva.cli.log_setup import split_level_flags

# A fresh interpreter: pytest has configured logging in this one.
SCRIPT = """
import logging, sys
from niva.cli.log_setup import configure_logging, split_level_flags
level, rest = split_level_flags(sys.argv[1:])
configure_logging(level)
configure_logging(level)  # a second command in the same process adds no second handler
log = logging.getLogger("niva.data.womd")
log.debug("debug line")
log.info("info line %d", 1)
log.warning("warning line")
logging.getLogger("distributed").info("third-party info")
print("stdout", rest)
"""


@pytest.mark.parametrize("flags, expect", [
    ([], ["info line 1", "warning line"]),
    (["--quiet"], ["warning line"]),
    (["-v"], ["debug line", "info line 1", "warning line"]),
    (["--verbose"], ["debug line", "info line 1", "warning line"]),
])
def test_level_flags_and_plain_format(flags, expect):
    done = subprocess.run([sys.executable, "-c", SCRIPT, *flags, "rollout", "--quiet"], capture_output=True,
                          text=True, check=True)
    assert done.stderr.splitlines() == expect
    assert done.stdout == "stdout ['rollout', '--quiet']\n"  # the command's own --quiet is left to it


def test_only_flags_before_the_command_count():
    assert split_level_flags(["-v", "--quiet", "eval-val", "-v"]) == (logging.WARNING, ["eval-val", "-v"])
    assert split_level_flags(["train", "--quiet"]) == (logging.INFO, ["train", "--quiet"])
