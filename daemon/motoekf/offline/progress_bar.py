"""A one-line progress bar on a terminal: nothing at all when the stream is not a TTY (a pipe, a log file)."""

from __future__ import annotations

import sys
import time
from typing import TextIO


def is_terminal(stream: TextIO) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # a closed or odd stream
        return False


class ProgressBar:
    """Label, bar, percent and elapsed time, redrawn with '\\r' at most every 0.2 s; only on a TTY."""

    def __init__(self, label: str, total: int, stream: TextIO | None = None, width: int = 30) -> None:
        self.label, self.total, self.width = label, max(int(total), 1), width
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = is_terminal(self.stream)
        self.done = 0
        self.start = time.perf_counter()
        self._last = -1.0

    def update(self, done: int, force: bool = False) -> None:
        self.done = min(int(done), self.total)
        if not self.enabled:
            return
        now = time.perf_counter()
        if not force and now - self._last < 0.2:
            return
        self._last = now
        frac = self.done / self.total
        fill = int(round(frac * self.width))
        self.stream.write(f"\r{self.label} [{'#' * fill}{'.' * (self.width - fill)}] {100 * frac:5.1f}% "
                          f"{now - self.start:6.1f} s")
        self.stream.flush()

    def clear(self) -> None:
        """Blank the bar's line (before other lines are printed on the terminal); the next update redraws it."""
        if self.enabled and self._last >= 0.0:
            self.stream.write("\r" + " " * (len(self.label) + self.width + 20) + "\r")
            self.stream.flush()
            self._last = -1.0

    def close(self) -> None:
        if not self.enabled:
            return
        self.update(self.total, force=True)
        self.stream.write("\n")
        self.stream.flush()
