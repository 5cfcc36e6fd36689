"""Hesai XT32 GPS packet (512 bytes, UDP port 10110): the sensor's view of its GNSS input.

Layout (``shared/reference/lidar-formats.md`` section 2.3, from the XT16/XT32M2X manuals):

    0    2  header 0xFF 0xEE (the reverse of the point-cloud SOP)
    2    6  date in ASCII: year, month, day, two characters each, units digit first
    8    6  time in ASCII: second, minute, hour, two characters each, units digit first
    14   4  reserved (older models: microseconds)
    18 100  the NMEA sentence the sensor received ($GPRMC or $GPGGA), NUL/0xDF padded
    118 388 reserved (0xDF)
    506  1  positioning status (RMC 'A'/'V'/NUL; the fix quality for GGA)
    507  1  PPS lock flag: 1 locked, 0 not locked
    508  4  reserved

A packet is rejected (counted, dropped) when its size, header, date/time digits or PPS flag
are wrong. A packet whose NMEA sentence is missing or fails its checksum is kept (the PPS
flag and the date still mean something) and counted as ``gps_nmea_invalid``.
"""

from __future__ import annotations

import calendar
from collections import Counter
from dataclasses import dataclass

import pynmea2

GPS_PACKET_SIZE = 512
GPS_HEADER = b"\xff\xee"
DEFAULT_GPS_PORT = 10110
NMEA_OFFSET, NMEA_SIZE = 18, 100
STATUS_OFFSET, PPS_OFFSET = 506, 507
NS = 1_000_000_000
GPS_REASONS = ("short", "long", "bad_header", "bad_datetime", "bad_pps_flag")
_DIGITS = frozenset(b"0123456789")


class GpsPacketError(ValueError):
    """A GPS packet that cannot be used; ``reason`` is one of GPS_REASONS."""

    def __init__(self, reason: str, detail: str = "") -> None:
        self.reason = reason
        super().__init__(f"{reason}: {detail}" if detail else reason)


@dataclass(frozen=True)
class GpsPacket:
    """One decoded GPS packet."""

    t_ns: int | None  # UTC of the date/time fields (whole second); None when not a real date
    pps_locked: bool
    status: str  # positioning status byte: "A", "V", "" (NUL) or a GGA quality digit
    nmea: str | None  # the sentence when its checksum is valid, else None
    sentence_type: str | None = None  # "RMC", "GGA", ...
    lat_deg: float | None = None
    lon_deg: float | None = None
    fix_valid: bool = False  # RMC status A, or GGA quality > 0

    @property
    def nmea_valid(self) -> bool:
        return self.nmea is not None


def _pairs(field: bytes) -> tuple[int, int, int]:
    """Three two-digit numbers, each written units digit first."""
    d = [b - 48 for b in field]
    return d[0] + 10 * d[1], d[2] + 10 * d[3], d[4] + 10 * d[5]


def _utc_ns(year: int, month: int, day: int, hour: int, minute: int, second: int) -> int | None:
    if not (1 <= month <= 12 and 1 <= day <= calendar.monthrange(2000 + year, month)[1]
            and hour < 24 and minute < 60 and second < 61):
        return None
    return calendar.timegm((2000 + year, month, day, hour, minute, second, 0, 0, 0)) * NS


def _sentence(field: bytes) -> str | None:
    """The text from ``$`` to two characters after ``*``, when it is printable ASCII."""
    start = field.find(b"$")
    if start < 0:
        return None
    star = field.find(b"*", start)
    if star < 0 or star + 3 > len(field):
        return None
    raw = field[start:star + 3]
    if any(b < 0x20 or b > 0x7E for b in raw):
        return None
    return raw.decode("ascii")


def _parse_nmea(text: str | None) -> tuple[str | None, str | None, float | None,
                                           float | None, bool]:
    """(sentence, type, lat, lon, fix valid) of a checksum-valid sentence."""
    if text is None:
        return None, None, None, None, False
    try:
        msg = pynmea2.parse(text, check=True)
    except (pynmea2.ParseError, pynmea2.ChecksumError, ValueError, TypeError, AttributeError):
        return None, None, None, None, False
    kind = getattr(msg, "sentence_type", None)
    lat = lon = None
    fix = False
    try:
        if getattr(msg, "lat", "") and getattr(msg, "lon", ""):
            lat, lon = float(msg.latitude), float(msg.longitude)
        if kind == "RMC":
            fix = msg.status == "A"
        elif kind == "GGA":
            fix = int(msg.gps_qual or 0) > 0
    except (ValueError, TypeError, AttributeError):
        lat = lon = None
        fix = False
    return text, kind, lat, lon, fix


def decode_gps_packet(payload: bytes) -> GpsPacket:
    """Decode one packet; raises :class:`GpsPacketError` when it cannot be used."""
    n = len(payload)
    if n != GPS_PACKET_SIZE:
        raise GpsPacketError("short" if n < GPS_PACKET_SIZE else "long", f"{n} bytes")
    if payload[:2] != GPS_HEADER:
        raise GpsPacketError("bad_header", payload[:2].hex())
    datetime_field = payload[2:14]
    if not _DIGITS.issuperset(datetime_field):
        raise GpsPacketError("bad_datetime", repr(datetime_field))
    pps = payload[PPS_OFFSET]
    if pps > 1:
        raise GpsPacketError("bad_pps_flag", str(pps))
    year, month, day = _pairs(datetime_field[:6])
    second, minute, hour = _pairs(datetime_field[6:])
    status_byte = payload[STATUS_OFFSET]
    status = chr(status_byte) if 0x20 < status_byte < 0x7F else (
        str(status_byte) if status_byte < 10 and status_byte else "")
    nmea, kind, lat, lon, fix = _parse_nmea(
        _sentence(payload[NMEA_OFFSET:NMEA_OFFSET + NMEA_SIZE]))
    return GpsPacket(_utc_ns(year, month, day, hour, minute, second), pps == 1, status,
                     nmea, kind, lat, lon, fix)


class GpsDecoder:
    """GPS packets in, :class:`GpsPacket` out; rejects are counted under ``gps_rejected_*``.

    ``locked(rx_ns)`` is True while the last valid packet said PPS locked and arrived less
    than ``hold_s`` before ``rx_ns`` (the sensor sends one a second; a silent GPS port means
    nothing is known about the lock any more).
    """

    def __init__(self, counters: Counter[str] | None = None, hold_s: float = 3.0) -> None:
        self.counters: Counter[str] = counters if counters is not None else Counter()
        self.hold_ns = int(hold_s * NS)
        self.last: GpsPacket | None = None
        self.last_rx_ns: int | None = None

    def feed(self, payload: bytes, rx_ns: int) -> GpsPacket | None:
        c = self.counters
        c["gps_packets"] += 1
        try:
            pkt = decode_gps_packet(payload)
        except GpsPacketError as err:
            c[f"gps_rejected_{err.reason}"] += 1
            return None
        if pkt.nmea is None:
            c["gps_nmea_invalid"] += 1
        if pkt.t_ns is None:
            c["gps_time_invalid"] += 1
        c["gps_pps_locked" if pkt.pps_locked else "gps_pps_unlocked"] += 1
        self.last, self.last_rx_ns = pkt, rx_ns
        return pkt

    def locked(self, rx_ns: int) -> bool:
        return (self.last is not None and self.last.pps_locked and self.last_rx_ns is not None
                and abs(rx_ns - self.last_rx_ns) <= self.hold_ns)
