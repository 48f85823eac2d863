"""Progress bars (``niva.progress``) stay a few lines in a log file and a live bar on a terminal."""

from __future__ import annotations

import io

from niva.progress import LOG_INTERVAL_S, progress_bar


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_a_log_file_gets_a_few_lines_for_a_thousand_quick_updates():
    log = io.StringIO()  # not a terminal, like a CI or cluster log
    with progress_bar(total=1000, desc="rollout", unit="scenario", file=log) as bar:
        for _ in range(1000):
            bar.update(1)
    redraws = [line for line in log.getvalue().replace("\r", "\n").splitlines() if line.strip()]
    assert 1 <= len(redraws) <= 3, redraws  # the start and the end, not a line per update
    assert "1000/1000" in redraws[-1]
    assert bar.mininterval == LOG_INTERVAL_S


def test_a_terminal_keeps_tqdms_live_bar_and_the_callers_settings_win():
    assert progress_bar(total=1, file=_Terminal()).mininterval == 0.1  # tqdm's own default
    assert progress_bar(total=1, file=io.StringIO(), mininterval=2.0).mininterval == 2.0


def test_disable_and_iterables_pass_through():
    log = io.StringIO()
    assert list(progress_bar(range(5), file=log, disable=True)) == [0, 1, 2, 3, 4]
    assert log.getvalue() == ""
