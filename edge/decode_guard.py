"""A decoder that keeps failing is a driver failure: the guard every datagram callback calls
its decoder through.

Datagram callbacks run inside asyncio's protocol machinery, where an exception goes nowhere
useful: it is logged per datagram (thousands of lines a second) and the driver's ``run`` never
hears of it. :class:`DecodeGuard` counts each exception (``decode_exceptions``), logs the
first one with its traceback and no later ones, and once the decoder has raised
``max_consecutive`` times in a row (a good decode resets the run) or ``max_per_window`` times
within ``window_s``, hands a :class:`~edge.errors.DriverError` to the ``on_fatal`` callback the
driver armed it with (the driver sets the future its ``run`` awaits), so the supervisor
restarts the driver with backoff and the status shows the restart.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from collections.abc import Callable
from typing import TypeVar

from edge.errors import DriverError

_LOG = logging.getLogger(__name__)
T = TypeVar("T")
Fatal = Callable[[DriverError], None]

DEFAULT_MAX_CONSECUTIVE = 50
DEFAULT_MAX_PER_WINDOW = 1000
DEFAULT_WINDOW_S = 10.0


class DecodeGuard:
    """Calls a decoder, turning its exceptions into counts and, when they persist, a failure."""

    def __init__(self, sensor: str, counters: Counter[str], *,
                 max_consecutive: int = DEFAULT_MAX_CONSECUTIVE,
                 max_per_window: int = DEFAULT_MAX_PER_WINDOW,
                 window_s: float = DEFAULT_WINDOW_S,
                 monotonic: Callable[[], float] = time.monotonic) -> None:
        if max_consecutive < 1 or max_per_window < 1 or window_s <= 0:
            raise ValueError("max_consecutive, max_per_window and window_s must be positive")
        self.sensor = sensor
        self.counters = counters
        self.max_consecutive = max_consecutive
        self.max_per_window = max_per_window
        self.window_s = window_s
        self._mono = monotonic
        self._on_fatal: Fatal | None = None
        self._consecutive = 0
        self._window_start = 0.0
        self._in_window = 0
        self._logged = False  # the first traceback of the driver's life; later ones are counted
        self.last_error: str | None = None

    def arm(self, on_fatal: Fatal) -> None:
        """Start a run: failures go to ``on_fatal`` (once) and the streaks start again."""
        self._on_fatal = on_fatal
        self._consecutive = 0
        self._in_window = 0
        self._window_start = self._mono()

    def call(self, fn: Callable[..., T], *args: object) -> T | None:
        """``fn(*args)``, or None when it raised (counted, and perhaps fatal)."""
        try:
            result = fn(*args)
        except Exception as exc:  # noqa: BLE001 - a decoder bug must not escape the callback
            self._failed(exc)
            return None
        self._consecutive = 0
        return result

    def _failed(self, exc: Exception) -> None:
        self.counters["decode_exceptions"] += 1
        self.last_error = f"{type(exc).__name__}: {exc}"
        if not self._logged:
            self._logged = True
            _LOG.error("%s: the decoder raised (%s); counted as decode_exceptions, further ones "
                       "are not logged; %d in a row restart the driver", self.sensor,
                       self.last_error, self.max_consecutive, exc_info=exc)
        self._consecutive += 1
        now = self._mono()
        if now - self._window_start > self.window_s:
            self._window_start, self._in_window = now, 0
        self._in_window += 1
        if self._consecutive >= self.max_consecutive:
            why = f"{self._consecutive} in a row"
        elif self._in_window >= self.max_per_window:
            why = f"{self._in_window} in {self.window_s:g} s"
        else:
            return
        on_fatal, self._on_fatal = self._on_fatal, None
        if on_fatal is not None:
            self.counters["decode_failures"] += 1
            on_fatal(DriverError(f"{self.sensor}: the decoder keeps failing ({why}; last: "
                                 f"{self.last_error})"))
