"""autospeed_rl._progress: live bars on a terminal, a few short lines in a file."""

import io

import pytest

from autospeed_rl import _progress
from autospeed_rl._progress import progress_bar


class Terminal(io.StringIO):
    def isatty(self):
        return True


def test_a_terminal_gets_tqdms_redrawn_bar():
    screen = Terminal()
    for _ in progress_bar(range(3), desc="eval", file=screen, mininterval=0, miniters=1):
        pass
    assert screen.getvalue().count("\r") >= 4  # a redraw per item on the same line


def test_a_file_gets_a_line_a_minute_and_the_last_state_even_when_not_left(monkeypatch):
    clock = iter(range(0, 10_000, 7))  # each reading of the clock 7 s later
    monkeypatch.setattr("tqdm.std.time", lambda: next(clock))  # the clock a bar reads
    log = io.StringIO()
    bar = progress_bar(total=100, desc="eval autospeed_high_gain x2", file=log, leave=False)
    for _ in range(100):
        bar.update()
        bar.set_postfix(loss="0.1234", ratio="1.80", refresh=False)
    bar.close()
    text = log.getvalue()
    lines = text.splitlines()
    assert "\r" not in text and all(len(line) <= _progress.LOG_COLUMNS for line in lines)
    # 100 updates 7 s apart: a line at most every 60 s, plus the first and the last
    assert 2 < len(lines) <= 2 + 100 * 7 // 60
    assert "100/100" in lines[-1] and "ratio=1.80" in lines[-1]


def test_a_disabled_bar_writes_nothing():
    log = io.StringIO()
    assert list(progress_bar(range(3), desc="collect", enabled=False, file=log)) == [0, 1, 2]
    assert log.getvalue() == ""


@pytest.mark.parametrize("stream", [io.StringIO(), Terminal()])
def test_the_bar_counts_what_it_iterates(stream):
    bar = progress_bar(range(5), desc="x", file=stream)
    assert list(bar) == list(range(5)) and bar.n == 5
