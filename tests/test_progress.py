"""Progress bars: redrawn in place on a terminal, sparse whole lines in a log."""

import io

import pytest

from icadapt import progress
from icadapt.progress import progress_bar


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


@pytest.fixture
def clock(monkeypatch):
    """A clock the test moves by hand."""
    now = [1000.0]
    monkeypatch.setattr(progress.time, "monotonic", lambda: now[0])
    return now


def test_a_log_gets_the_first_state_one_line_per_interval_and_the_last(clock):
    log = io.StringIO()
    with progress_bar(total=100, desc="collect", unit="ep", file=log, mininterval=0) as bar:
        for step in range(100):
            clock[0] += 1.0  # 100 updates a second apart: 30 s between lines gives lines at 30, 60 and 90
            bar.update(1)
            bar.set_postfix(kept=step + 1)
    text = log.getvalue()
    assert "\r" not in text and "\x1b" not in text
    lines = text.splitlines()
    assert len(lines) == 5, lines
    assert lines[0].startswith("collect:   0%") and lines[-1].startswith("collect: 100%")
    assert "100/100" in lines[-1] and "kept=100" in lines[-1]
    assert all(line.startswith("collect: ") for line in lines)


def test_a_terminal_gets_tqdm_as_it_is():
    term = Terminal()
    with progress_bar(range(3), desc="train", file=term) as bar:
        for _ in bar:
            pass
    assert "\r" in term.getvalue() and "3/3" in term.getvalue()


def test_a_disabled_bar_writes_nothing():
    log = io.StringIO()
    for _ in progress_bar(range(3), file=log, disable=True):
        pass
    assert log.getvalue() == ""
