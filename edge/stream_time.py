"""Time plausibility of one sensor's packet stream: stale or foreign packets are dropped.

A packet whose sensor time lies far from the stream's running time (a replayed copy from
minutes ago, a second sensor with another clock, garbage that happens to parse) must not join a
frame: its time would become the frame's time stamp and sway the judgement of the sensor's
clock. :class:`StreamTimeGate` keeps the time of the last packet it admitted and admits a packet
whose time lies within ``window_ns`` of it, backwards, or forwards by ``window_ns`` plus the
host time elapsed since (so an outage, or a late read after an event-loop stall, is not a
jump). Everything else is counted ``stale_or_foreign`` and dropped, in O(1) per packet.

A real sensor clock can step (PTP or PPS lock acquired, a GNSS time fix): a run of
``step_after`` rejected packets that are consistent among themselves, outnumbering the
inconsistent ones and with no admitted packet between them, is accepted as the stream's new
time (``clock_steps``).
"""

from __future__ import annotations

import logging
from collections import Counter

_LOG = logging.getLogger(__name__)


class StreamTimeGate:
    """Admits packets whose sensor time fits the stream's; O(1) per packet."""

    def __init__(self, sensor: str, counters: Counter[str], window_ns: int,
                 step_after: int = 32) -> None:
        self.sensor = sensor
        self.counters = counters
        self.window_ns = int(window_ns)
        self.step_after = step_after
        self._t: int | None = None  # sensor time of the last admitted packet
        self._rx = 0  # its host receive time
        self._cand_t = 0  # the rejected run that may be a clock step
        self._cand_rx = 0
        self._cand_run = 0
        self._cand_misses = 0
        self._step_logged = False

    def reset(self) -> None:
        """Forget the stream (a new stream starts from the next packet)."""
        self._t = None
        self._cand_run = 0

    def _fits(self, t: int, ref_t: int, ref_rx: int, rx: int) -> bool:
        return ref_t - self.window_ns <= t <= ref_t + max(rx - ref_rx, 0) + self.window_ns

    def admit(self, sensor_ns: int, rx_ns: int) -> bool:
        """Whether a packet stamped ``sensor_ns`` (received at ``rx_ns``) belongs."""
        if self._t is None or self._fits(sensor_ns, self._t, self._rx, rx_ns):
            self._t, self._rx = sensor_ns, rx_ns
            self._cand_run = 0
            return True
        self.counters["stale_or_foreign"] += 1
        if self._cand_run and self._fits(sensor_ns, self._cand_t, self._cand_rx, rx_ns):
            self._cand_run += 1
        elif self._cand_misses < self._cand_run:
            self._cand_misses += 1
            return False
        else:
            self._cand_run, self._cand_misses = 1, 0
        self._cand_t, self._cand_rx = sensor_ns, rx_ns
        if self._cand_run < self.step_after:
            return False
        self.counters["clock_steps"] += 1
        (_LOG.debug if self._step_logged else _LOG.warning)(
            "%s: the sensor clock stepped by %+.3f s; following it (counted as clock_steps)",
            self.sensor, (sensor_ns - self._t) / 1e9)
        self._step_logged = True
        self._t, self._rx = sensor_ns, rx_ns
        self._cand_run = 0
        return True
