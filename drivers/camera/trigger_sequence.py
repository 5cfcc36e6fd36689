"""Which trigger pulse each frame of a triggered camera belongs to, from the sequence of
frames rather than one receive time alone. I/O-free and deterministic, so replaying the
recorded receive times and ``X-Timestamp`` values gives the same labels.

A frame is received at ``rx = pulse + latency + delay`` with ``delay >= 0``; a loaded host or
a busy camera makes ``delay`` large now and then (bursts, a period or more). A frame is
never labelled with a pulse after ``rx - latency``, and no two frames take one pulse.

With the camera's own frame time (the ``X-Timestamp`` header) a camera on UTC (its time at
most ``UTC_WINDOW_NS`` before the receive time, within ``max_error`` of a pulse) names its
pulse outright. On a clock of its own (only differences are used) the frames form a
*chain*: the pulses between two frames are counted from their camera-time difference, so
a frame late by any amount keeps its own pulse. The chain's
anchor is the latest one that labels no frame after its receive time (the running minimum
of ``rx - latency - pulse`` over the chain); the chain labels frames (TimeQuality.GNSS) once
one of its frames came within ``max_error`` of its pulse. A camera-time step that does not
fit the pulse grid (wrong rate, a camera clock reset) starts a new chain.

Without a camera time each frame takes the latest pulse at or before ``rx - latency``. A
frame later than ``max_error`` is still labelled when the camera is in lock (an on-time frame
within the last ``LOCK_FRAMES``) and that pulse is the one right after the previous frame's,
so the sequence admits no other; otherwise it is a miss.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

if TYPE_CHECKING:
    from drivers.camera.trigger import TriggerClock

LOCK_FRAMES = 8  # without camera times: late frames are labelled this long after an on-time one
MAX_GAP_NS = 10_000_000_000  # a longer silence (or a camera clock jump) starts a new chain
UTC_WINDOW_NS = 2_000_000_000  # a camera time this close before its receive time is UTC

Verdict = Literal["on_time", "late", "miss", "repeat", "unlocked"]


@dataclass(frozen=True)
class Label:
    """The pulse a frame was matched to, and how: ``on_time`` (within max_error), ``late``
    (matched by the sequence, later than max_error), or not matched: ``miss`` (no pulse fits),
    ``repeat`` (its pulse already has a frame), ``unlocked`` (a chain not yet confirmed)."""

    instant_ns: int
    delay_ns: int  # rx - latency - instant
    verdict: Verdict

    @property
    def ok(self) -> bool:
        return self.verdict in ("on_time", "late")


class TriggerSequence:
    """Labels one camera stream's frames in arrival order (one per stream of a stereo pair)."""

    def __init__(self, clock: TriggerClock) -> None:
        self.clock = clock
        self._prev: int | None = None  # pulse index of the previous frame
        self._cam: int | None = None  # its camera time
        self._best: int | None = None  # the chain's least delay under its current anchor
        self._top: int | None = None  # the latest pulse given to a frame: none gets it again
        self._since_on_time = LOCK_FRAMES  # rx-only: frames since the last on-time one

    def label(self, rx_ns: int, camera_ns: int | None = None) -> Label:
        x = rx_ns - self.clock.latency_ns
        naive = self.clock.index_of(x)
        if camera_ns is not None:
            return self._chained(x, naive, camera_ns)
        self._cam = None
        return self._alone(x, naive)

    def _on_utc(self, x: int, naive: int, cam: int) -> int | None:
        """The pulse a UTC camera time falls on (within max_error), when it is not after the
        frame's receive time; None for a camera clock of its own or a time between pulses."""
        rx = x + self.clock.latency_ns
        if not 0 <= rx - cam <= UTC_WINDOW_NS:
            return None
        g = self.clock.nearest_index(cam)
        if abs(self.clock.instant(g) - cam) > self.clock.max_error_ns or g > naive:
            return None
        return g

    def _verdict(self, x: int, g: int) -> tuple[int, bool]:
        delay = x - self.clock.instant(g)
        return delay, delay <= self.clock.max_error_ns

    def _alone(self, x: int, naive: int) -> Label:
        delay, on_time = self._verdict(x, naive)
        inst = self.clock.instant(naive)
        if self._prev is not None and naive <= self._prev:
            return Label(inst, delay, "repeat")
        follows = self._prev is not None and naive == self._prev + 1
        self._prev = naive
        if on_time:
            self._since_on_time = 0
            return Label(inst, delay, "on_time")
        self._since_on_time += 1
        if follows and self._since_on_time <= LOCK_FRAMES:
            return Label(inst, delay, "late")
        return Label(inst, delay, "miss")

    def _chained(self, x: int, naive: int, cam: int) -> Label:
        g = naive
        utc = self._on_utc(x, naive, cam)
        if utc is not None:  # the camera's clock is UTC and names the pulse itself
            g, self._best = utc, 0
        elif self._prev is not None and self._cam is not None:
            step = cam - self._cam
            if 0 < step <= MAX_GAP_NS:
                at = self.clock.instant(self._prev) + step
                cand = self.clock.nearest_index(at)
                fits = abs(self.clock.instant(cand) - at) <= self.clock.max_error_ns
                if cand == self._prev and fits:  # two frames within one pulse's tolerance
                    self._cam = cam
                    return Label(self.clock.instant(cand), x - self.clock.instant(cand),
                                 "repeat")
                if fits:
                    g = cand
                else:
                    self._best = None  # off the grid: a new chain from this frame
            else:
                self._best = None
        else:
            self._best = None
        if g > naive:  # the anchor labels this frame after its receive time: move it back
            g, self._best = naive, None
        delay, on_time = self._verdict(x, g)
        self._prev, self._cam = g, cam
        self._best = delay if self._best is None else min(self._best, delay)
        if self._top is not None and g <= self._top:  # an earlier frame took it (too late)
            return Label(self.clock.instant(g), delay, "repeat")
        if self._best > self.clock.max_error_ns:
            return Label(self.clock.instant(g), delay, "unlocked")
        self._top = g
        return Label(self.clock.instant(g), delay, "on_time" if on_time else "late")
