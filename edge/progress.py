"""A one-line progress meter for long jobs (rendering, training, replays) on stderr."""

from __future__ import annotations

import sys
import time


class Progress:
    """``progress(done, total, t0, extra)`` redraws one line at most twice a second on a
    terminal; a log file gets a line every 10 s instead, and always the last one."""

    def __init__(self, what: str = "items") -> None:
        self.what = what
        self._last = 0.0
        self._tty = sys.stderr.isatty()

    def __call__(self, done: int, total: int, t0: float, extra: str = "") -> None:
        now = time.monotonic()
        if done < total and now - self._last < (0.5 if self._tty else 10.0):
            return
        self._last = now
        el = now - t0
        eta = el / done * (total - done) if done else 0.0
        end = "\n" if done == total or not self._tty else ""
        sys.stderr.write(f"{chr(13) if self._tty else ''}{self.what} {done}/{total}  {extra}"
                         f"{el:5.0f} s elapsed, ~{eta:4.0f} s left{end}")
        sys.stderr.flush()
