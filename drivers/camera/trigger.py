"""Frame capture times: host receive time, the hardware-trigger instant, or the stream's
``X-Timestamp`` part header. I/O-free; the same code stamps live frames and replayed ones.

A camera triggered from the PPS-derived clock exposes at ``S + phase + k / rate`` for every
UTC second ``S`` and ``k = 0, 1, ...`` while ``k / rate < 1``. A frame received at ``rx`` is
labelled with the latest such instant at or before ``rx - latency``, when that instant lies
within ``max_error`` of it (TimeQuality.GNSS); otherwise it keeps its receive time
(TimeQuality.HOST) and ``trigger_misses`` counts it. ``latency`` is therefore the *least*
delay from trigger to arrival and ``max_error`` the spread above it. The host clock is
assumed disciplined to GNSS time (chrony/gpsd on PPS), which is what "PPS-derived" means here.

On replay the snapping is re-applied to the recorded receive times, which gives the same
instants; header times replay from the recorded ``stamps`` stream (the header's value).
"""

from __future__ import annotations

import logging
from collections import Counter
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from drivers.camera.options import NS, CameraOptions, TimeSource, TriggerOptions
from edge.messages import TimeQuality
from edge.timebase import judge_sensor_clock

_LOG = logging.getLogger(__name__)


@dataclass(frozen=True)
class TriggerClock:
    """Trigger instants ``phase + k / rate`` after each UTC second, in integer ns."""

    rate_hz: float
    phase_ns: int = 0
    latency_ns: int = 0
    max_error_ns: int = 0

    @classmethod
    def from_options(cls, t: TriggerOptions) -> TriggerClock:
        return cls(t.rate_hz, round(t.phase_s * NS), round(t.latency_ms * 1e6),
                   round(t.max_error * 1e6))

    def _offset(self, k: np.ndarray) -> np.ndarray:
        """ns from the (phased) second to its k-th pulse."""
        return np.floor(k * (NS / self.rate_hz)).astype(np.int64)

    def snap_many(self, rx_ns: npt.ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """(trigger instant, within max_error) for each receive time, vectorised."""
        x = np.asarray(rx_ns, dtype=np.int64) - self.latency_ns - self.phase_ns
        sec = x // NS
        frac = x - sec * NS  # in [0, 1 s)
        k = np.floor(frac * (self.rate_hz / NS))
        # float rounding at an exact pulse instant: step k so that offset(k) <= frac < next
        k = np.where(self._offset(k) > frac, k - 1, k)
        nxt = k + 1
        k = np.where((nxt < self.rate_hz) & (self._offset(nxt) <= frac), nxt, k)
        k = np.maximum(k, 0)
        off = self._offset(k)
        instant = sec * NS + self.phase_ns + off
        return instant, (frac - off) <= self.max_error_ns

    def snap(self, rx_ns: int) -> int | None:
        """The trigger instant of a frame received at ``rx_ns``, or None (no trigger fits)."""
        inst, ok = self.snap_many(np.array([rx_ns]))
        return int(inst[0]) if bool(ok[0]) else None


def parse_stamp(value: bytes | str) -> int | None:
    """An ``X-Timestamp`` value (UTC integer ns) or None when it is not one."""
    text = value.decode("ascii", "replace") if isinstance(value, bytes) else value
    text = text.strip()
    if not text.isdigit() or len(text) > 20:
        return None
    return int(text)


class Stamper:
    """Picks each frame's capture time and quality from the configured time source."""

    def __init__(self, source: TimeSource, trigger: TriggerClock | None = None,
                 counters: Counter[str] | None = None, name: str = "") -> None:
        if source == "trigger" and trigger is None:
            raise ValueError("trigger time stamps need a TriggerClock")
        self.source, self.trigger = source, trigger
        self.counters: Counter[str] = Counter() if counters is None else counters
        self.label = f"{name}: " if name else ""

    @classmethod
    def from_options(cls, o: CameraOptions, counters: Counter[str] | None = None,
                     name: str = "") -> Stamper:
        clock = TriggerClock.from_options(o.trigger) if o.trigger is not None else None
        return cls(o.timestamps, clock, counters, name)

    def stamp(self, rx_ns: int, header_ns: int | None = None) -> tuple[int, TimeQuality]:
        """(capture time, its quality) of a frame received at ``rx_ns``."""
        if self.source == "trigger":
            assert self.trigger is not None
            inst, ok = self.trigger.snap_many(np.array([rx_ns]))
            if bool(ok[0]):
                return int(inst[0]), TimeQuality.GNSS
            late = (rx_ns - self.trigger.latency_ns - int(inst[0])) / 1e6
            self._miss("trigger_misses", f"a frame came {late:.1f} ms after its latest trigger "
                       f"plus latency_ms, over max_error_ms {self.trigger.max_error_ns / 1e6:g}; "
                       "host time is used (check latency_ms and phase_s)")
        elif self.source == "header":
            if header_ns is None:
                self._miss("header_missing", "a part without an X-Timestamp header; host "
                           "time is used")
            elif judge_sensor_clock(header_ns, rx_ns).quality == TimeQuality.HOST:
                self._miss("header_implausible", f"X-Timestamp {header_ns} is far from the "
                           f"host clock ({rx_ns}); host time is used")
            else:
                return header_ns, TimeQuality.SENSOR
        return rx_ns, TimeQuality.HOST

    def _miss(self, key: str, msg: str) -> None:
        """Count a frame that fell back to host time; the first of each kind is logged."""
        if not self.counters[key]:
            _LOG.warning("%s%s", self.label, msg)
        self.counters[key] += 1
