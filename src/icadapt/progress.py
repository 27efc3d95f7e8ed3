"""Progress bars that redraw in place on a terminal and write sparse whole lines anywhere else.

tqdm redraws a bar by writing a carriage return and the new state; a terminal shows one line, but a
log file, a pipe or CI keeps every redraw, one ever-growing line of them. `progress_bar` takes
tqdm's arguments and, when its stream (stderr unless ``file`` says otherwise) is not a terminal,
writes the bar's state as a line of its own: the first, then at most one every ``LOG_INTERVAL``
seconds, and the last when the bar closes.
"""

from __future__ import annotations

import math
import re
import sys
import time
from collections.abc import Iterable
from typing import Any, TextIO

from tqdm.auto import tqdm

# Seconds between two lines of one bar when its stream is not a terminal.
LOG_INTERVAL = 30.0
# What tqdm writes to redraw: a carriage return before each new state, a newline when a bar closes (and,
# for a bar below another, newlines and cursor-up codes to reach its row).
_REDRAW = re.compile(r"(\r|\n)")
_CURSOR_UP = "\x1b[A"


def _is_terminal(stream: Any) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # no isatty, or a closed stream
        return False


class _Lines:
    """A stream for tqdm that turns its redraws into whole lines, at most one every ``interval`` seconds.

    The latest state is held back until the interval has passed; a bar that closes writes its last one.
    """

    def __init__(self, stream: TextIO, interval: float) -> None:
        self._stream = stream
        self._interval = interval
        self._pending = ""
        self._last = ""
        self._written_at = -math.inf
        self.encoding = getattr(stream, "encoding", None) or "utf-8"  # tqdm reads it to choose its glyphs

    def write(self, text: str) -> int:
        for part in _REDRAW.split(text.replace(_CURSOR_UP, "")):
            if part == "\n":
                self._emit()
            elif part != "\r" and (state := part.rstrip()):
                self._pending = state
                if time.monotonic() - self._written_at >= self._interval:
                    self._emit()
        return len(text)

    def _emit(self) -> None:
        if self._pending and self._pending != self._last:
            self._stream.write(self._pending + "\n")
            self._stream.flush()
            self._last, self._written_at = self._pending, time.monotonic()
        self._pending = ""

    def flush(self) -> None:
        self._stream.flush()


def progress_bar(iterable: Iterable[Any] | None = None, *, file: TextIO | None = None, **kwargs: Any) -> tqdm:
    """``tqdm(iterable, **kwargs)`` on a terminal; elsewhere the same bar as sparse whole lines (see above)."""
    stream = sys.stderr if file is None else file
    if not kwargs.get("disable") and not _is_terminal(stream):
        kwargs.update(file=_Lines(stream, LOG_INTERVAL), dynamic_ncols=False)
    elif file is not None:
        kwargs["file"] = file
    return tqdm(iterable, **kwargs)
