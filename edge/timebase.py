"""Sensor time -> one time scale (UTC ns), with a verdict on how far to trust it.

Sensor clocks lie until synchronised: an unsynced Hesai reports a date years off, an Ouster
counts from power-on. A stamp far from the host's UTC clock is not used; the message falls
back to host receive time and says so (TimeQuality.HOST). The PPS/NMEA-disciplined clock
model arrives with the timebase issue; this is its first, stateless part.
"""

from __future__ import annotations

from dataclasses import dataclass

from edge.messages import TimeQuality

NS = 1_000_000_000


@dataclass(frozen=True)
class ClockVerdict:
    offset_ns: int  # add to sensor times to put them on the common scale
    quality: TimeQuality


def judge_sensor_clock(
    sensor_ns: int, host_rx_ns: int, tolerance_s: float = 86_400.0, locked: bool = False
) -> ClockVerdict:
    """Trust ``sensor_ns`` when it lies within ``tolerance_s`` of the host's receive time.

    The default tolerance is wide (a day) on purpose: it must reject an unsynchronised
    sensor's 1970 or 2019 date, yet accept a simulator running faster than real time.
    """
    if abs(sensor_ns - host_rx_ns) <= tolerance_s * NS:
        return ClockVerdict(0, TimeQuality.GNSS if locked else TimeQuality.SENSOR)
    return ClockVerdict(host_rx_ns - sensor_ns, TimeQuality.HOST)
