"""NMEA 0183 GNSS / heading receiver over UDP or a serial port (driver "nmea_gnss").

Sentences are cut out of an arbitrary byte stream (any split, garbage, NULs, the doubled
``$$`` starts of ST Teseo receivers, sentences run together), their checksums checked, and
the few that matter parsed with pynmea2: GGA/GNS/RMC -> GnssFix, RMC/VTG -> Velocity.
Heading and attitude sentences give an Attitude each, with only the quantities the sentence
has (heading NaN when it has none): HDT/THS (true heading), HDG (magnetic + deviation +
variation, E positive), HDM (magnetic), ROT (rate of turn), XDR angular transducers (PTCH,
PITCH, ROLL, HEEL in degrees, as pypilot sends them) and the proprietary PASHR (time,
heading, roll, pitch, as gpsd's processPASHR reads the OxTS/Hemisphere/Applanix form). A
magnetic heading is a true heading only with a variation (HDG's own, or the configured
``magnetic_variation_deg``); without one it is counted (``magnetic_heading``) and kept as
``magnetic_heading_deg`` for the status, never published as true. Anything malformed is
counted and dropped.

NMEA gives only a time of day; the date comes from the last RMC or ZDA (the host's UTC date
until one arrives), and a time of day more than 12 h from the running clock crosses
midnight. Sentences without a time (VTG, HDT, THS, HDG, HDM, ROT, XDR) take the last epoch's time advanced by
the host clock. Every time is judged against the host clock (a receiver after a GPS week
rollover reports 1999) and falls back to host receive time when implausible.
"""

from __future__ import annotations

import asyncio
import datetime as dt
import logging
import math
import re
from collections import Counter
from typing import Any, ClassVar

import pynmea2
from pydantic import ConfigDict, Field, field_validator

from edge.config import SensorSpec
from edge.driver import Driver, Publish
from edge.errors import DriverError
from edge.hookspecs import hookimpl
from edge.messages import Attitude, AttitudeSource, GnssFix, Message, TimeQuality, Velocity
from edge.outputs.nmea import KNOT, checksum
from edge.serial_port import fail_once, serial_reader
from edge.timebase import ClockModel, judge_sensor_clock
from edge.udp import ListenOrPort, udp_listener

_LOG = logging.getLogger(__name__)

NS = 1_000_000_000
DAY_NS = 86_400 * NS
DEFAULT_UDP_PORT = 10110
MAX_LINE = 200  # longer than the standard's 82: RTK receivers print 8-decimal minutes
PPS_RETRY_MAX_S = 30.0  # a lost PPS file is looked for again at most this often
SOURCE_HOLD_NS = 5 * NS  # a preferred source seen this recently mutes the others
UNTIMED_HOLD_NS = 2 * NS  # untimed sentences borrow the last epoch's time this long
HANDLED = frozenset({"GGA", "GNS", "RMC", "VTG", "ZDA", "HDT", "THS", "HDG", "HDM", "ROT",
                     "XDR"})
PROPRIETARY = frozenset({"PASHR"})  # whole addresses, no talker
SPLIT_BY_HAND = frozenset({"THS", "HDG", "HDM", "ROT", "XDR", "PASHR"})  # not pynmea2's
# What kind of instrument a talker id names (NMEA 0183 talker table): GNSS receivers give a
# dual-antenna heading, HE (north-seeking gyro) and IN (integrated navigation) an inertial
# one, HC a magnetic compass (corrected to true when it sends HDT).
TALKER_SOURCE: dict[str, AttitudeSource] = {
    **dict.fromkeys(("GP", "GN", "GA", "GL", "GB", "BD", "GQ", "GI"), "gnss"),
    **dict.fromkeys(("HE", "HN", "IN", "AP"), "ins"),
    "HC": "compass",
}
XDR_PITCH = frozenset({"PTCH", "PITCH"})
XDR_ROLL = frozenset({"ROLL", "HEEL"})
_TOKEN = re.compile(rb"[$!][^$!\r\n]*")
_UNPRINTABLE = re.compile(rb"[^\x20-\x7e]")
_TOD = re.compile(r"(\d{2})(\d{2})(\d{2})(\.\d+)?")
_STATION = re.compile(r"\d{1,4}")  # differential reference station id, 0000-1023
_GNS_QUALITY = {"A": 1, "P": 1, "D": 2, "R": 4, "F": 5, "E": 6, "M": 7, "S": 8}
_EPOCH = dt.date(1970, 1, 1)


class NmeaGnssOptions(ListenOrPort):
    """Exactly one of ``listen`` (UDP) or ``port`` (serial)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    UDP_PORT: ClassVar[int | None] = DEFAULT_UDP_PORT
    ROLE: ClassVar[str] = "gnss"

    listen: str | None = Field(None, description="UDP host:port to receive on, e.g. 0.0.0.0:10110")
    port: str | None = Field(None, description="serial device, e.g. /dev/ttyACM0")
    baud: int = Field(115200, gt=0)
    talkers: list[str] | None = Field(None, description="accept only these talker ids (GP, GN..)")
    clock_tolerance_s: float = Field(86_400.0, gt=0,
                                     description="receiver time this far from the host's is "
                                                 "not trusted")
    require_checksum: bool = True
    pps: str | None = Field(None, description="the receiver's PPS device (/dev/ppsN): its "
                            "edges, read from the Linux PPS API, discipline the clock model")
    pps_assert_path: str | None = Field(None, description="the sysfs assert file to poll; "
                                        "default /sys/class/pps/<pps device name>/assert")
    magnetic_variation_deg: float | None = Field(
        None, ge=-180.0, le=180.0,
        description="magnetic variation (E positive): turns HDM, and HDG without its own "
                    "variation, into true heading")

    @field_validator("talkers")
    @classmethod
    def _talker_ids(cls, v: list[str] | None) -> list[str] | None:
        if v is None:
            return v
        bad = [t for t in v if len(t) != 2 or not t.isalnum()]
        if bad:
            raise ValueError(f"talker ids are two letters (GP, GN, ...), got {bad}")
        return [t.upper() for t in v]



def _tod_ns(text: str) -> int:
    """``hhmmss[.sss]`` -> nanoseconds since midnight."""
    m = _TOD.fullmatch(text)
    if not m:
        raise ValueError(f"bad time {text!r}")
    h, mi, s = int(m[1]), int(m[2]), int(m[3])
    if h > 23 or mi > 59 or s > 60:
        raise ValueError(f"bad time {text!r}")
    frac = round(float(m[4]) * NS) if m[4] else 0
    return ((h * 60 + mi) * 60 + s) * NS + frac


def _coord(text: str, hemi: str, is_lat: bool) -> float:
    """``(d)ddmm.mmmm`` plus hemisphere -> signed degrees."""
    whole, _, frac = text.partition(".")
    if len(whole) < 3 or not whole.isdigit() or (frac and not frac.isdigit()):
        raise ValueError(f"bad coordinate {text!r}")
    deg, minutes = int(whole[:-2]), float(f"{whole[-2:]}.{frac or '0'}")
    value = deg + minutes / 60.0
    pos, neg = ("N", "S") if is_lat else ("E", "W")
    if minutes >= 60.0 or value > (90.0 if is_lat else 180.0) or hemi not in (pos, neg):
        raise ValueError(f"bad coordinate {text!r} {hemi!r}")
    return -value if hemi == neg else value


def _at(fields: list[str], i: int) -> str:
    """Field ``i``, or '' when the sentence stops before it (older NMEA versions)."""
    return fields[i] if len(fields) > i else ""


def _nan(value: float | None) -> float:
    return math.nan if value is None else value


def _float(text: str | None) -> float | None:
    """A numeric field; None when empty."""
    if text is None or text == "":
        return None
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(f"bad number {text!r}")
    return value


class NmeaStreamParser:
    """Bytes in, GnssFix / Velocity / Attitude out; problems go to ``counters``."""

    def __init__(self, sensor: str, counters: Counter[str] | None = None, *,
                 require_checksum: bool = True, talkers: list[str] | None = None,
                 clock_tolerance_s: float = 86_400.0, max_line: int = MAX_LINE,
                 magnetic_variation_deg: float | None = None) -> None:
        self.sensor = sensor
        self.counters: Counter[str] = Counter() if counters is None else counters
        self.require_checksum = require_checksum
        self.talkers = frozenset(talkers) if talkers else None
        self.clock_tolerance_s = clock_tolerance_s
        self.max_line = max_line
        self._tail = b""
        self._date: dt.date | None = None  # last date from RMC/ZDA
        self._last_utc: int | None = None  # receiver UTC of the last timed sentence
        self._last_t = 0  # its time on the common scale, its quality, its host time
        self._last_q = TimeQuality.HOST
        self._last_host: int | None = None
        self._seen: dict[str, int] = {}  # sentence type -> host ns last seen
        self._alt = 0.0  # last GGA/GNS altitude, for RMC-only fixes
        self.magnetic_variation_deg = magnetic_variation_deg
        self.magnetic_heading_deg: float | None = None  # last magnetic heading (HDM/HDG)
        self._talker = ""
        self.timebase: ClockModel | None = None  # the daemon's clock model, when it has one

    def feed(self, data: bytes, host_rx_ns: int, final: bool = False) -> list[Message]:
        """Parse a chunk; ``final`` (one UDP datagram) flushes an unterminated last sentence."""
        buf = self._tail + data
        start = max(buf.rfind(b"$"), buf.rfind(b"!"))
        if not final and start >= 0 and max(buf.rfind(b"\r"), buf.rfind(b"\n")) < start:
            buf, self._tail = buf[:start], buf[start:]
            if len(self._tail) > self.max_line:
                self.counters["overlong"] += 1
                self._tail = b""
        else:
            self._tail = b""
        out: list[Message] = []
        used = 0
        for token in _TOKEN.findall(buf):
            used += len(token)
            self._sentence(token, host_rx_ns, out)
        junk = len(buf) - used - buf.count(b"\r") - buf.count(b"\n")
        if junk:
            self.counters["garbage_bytes"] += junk
        return out

    def _sentence(self, token: bytes, host_rx_ns: int, out: list[Message]) -> None:
        token = token.rstrip(b" \t")
        if len(token) <= 1:  # a lone start character, as in "$$GNGSA"
            return
        if len(token) > self.max_line:
            self.counters["overlong"] += 1
            return
        if token[:1] == b"!" or _UNPRINTABLE.search(token):
            self.counters["ignored" if token[:1] == b"!" else "malformed"] += 1
            return
        text = token.decode("ascii")
        star = text.rfind("*")
        if star < 0:
            self.counters["missing_checksum"] += 1
            if self.require_checksum:
                return
            body = text[1:]
        else:
            body, given = text[1:star], text[star + 1:]
            if given.upper() != checksum(body):
                self.counters["bad_checksum"] += 1
                return
        self.counters["sentences"] += 1
        address = body.split(",", 1)[0]
        kind = address[2:]
        if address in PROPRIETARY:
            kind = address
        elif len(address) != 5 or address.startswith("P") or kind not in HANDLED:
            self.counters["ignored"] += 1
            return
        elif self.talkers is not None and address[:2] not in self.talkers:
            self.counters["filtered"] += 1
            return
        self._talker = address[:2]
        try:
            if kind in SPLIT_BY_HAND:
                getattr(self, f"_{kind.lower()}")(body.split(","), host_rx_ns, out)
            else:
                msg = pynmea2.parse("$" + body)
                getattr(self, f"_{kind.lower()}")(msg, host_rx_ns, out)
        except Exception as err:  # anything a device sends must be survivable
            self.counters["parse_error"] += 1
            _LOG.debug("%s: cannot parse %r: %s", self.sensor, text, err)

    # --- time ---------------------------------------------------------------------------

    def _stamp(self, tod: str, host_rx_ns: int, date: dt.date | None = None) -> tuple[int, TimeQuality]:
        """Receiver time of day (+ date) -> (t_ns on the common scale, TimeQuality)."""
        tod_ns = _tod_ns(tod)
        if date is not None:
            utc = (date - _EPOCH).days * DAY_NS + tod_ns
            self._date = date
        else:
            if self._date is not None and self._last_utc is not None:
                assert self._last_host is not None
                ref = self._last_utc + (host_rx_ns - self._last_host)
            else:
                ref = host_rx_ns
            utc = ref - ref % DAY_NS + tod_ns
            if utc - ref > DAY_NS // 2:
                utc -= DAY_NS
            elif ref - utc > DAY_NS // 2:
                utc += DAY_NS
        verdict = (judge_sensor_clock(utc, host_rx_ns, self.clock_tolerance_s)
                   if self.timebase is None else
                   self.timebase.judge(self.sensor, utc, host_rx_ns, False,
                                       self.clock_tolerance_s))
        self._last_utc, self._last_host = utc, host_rx_ns
        self._last_t, self._last_q = utc + verdict.offset_ns, verdict.quality
        return self._last_t, verdict.quality

    def _untimed(self, host_rx_ns: int) -> tuple[int, TimeQuality]:
        if self._last_host is not None and 0 <= host_rx_ns - self._last_host <= UNTIMED_HOLD_NS:
            return self._last_t + (host_rx_ns - self._last_host), self._last_q
        return host_rx_ns, TimeQuality.HOST

    def _recent(self, kinds: tuple[str, ...], host_rx_ns: int) -> bool:
        return any(host_rx_ns - self._seen.get(k, -SOURCE_HOLD_NS - 1) <= SOURCE_HOLD_NS
                   for k in kinds)

    # --- sentences ----------------------------------------------------------------------

    def _gga(self, msg: Any, host_rx_ns: int, out: list[Message]) -> None:
        self._seen["GGA"] = host_rx_ns
        quality = int(msg.data[5] or 0)
        if quality == 0:
            self.counters["no_fix"] += 1
            return
        d = msg.data
        self._fix(msg, host_rx_ns, quality, d[6], d[7], d[8], _at(d, 10), _at(d, 12),
                  _at(d, 13), out)

    def _gns(self, msg: Any, host_rx_ns: int, out: list[Message]) -> None:
        if self._recent(("GGA",), host_rx_ns):
            return
        self._seen["GNS"] = host_rx_ns
        quality = max((_GNS_QUALITY.get(c, 0) for c in msg.data[5]), default=0)
        if quality == 0:
            self.counters["no_fix"] += 1
            return
        d = msg.data
        self._fix(msg, host_rx_ns, quality, d[6], d[7], d[8], _at(d, 9), _at(d, 10),
                  _at(d, 11), out)

    def _fix(self, msg: Any, host_rx_ns: int, quality: int, sats: str, hdop: str, alt: str,
             geoid: str, age: str, station: str, out: list[Message]) -> None:
        lat = _coord(msg.data[1], msg.data[2], True)
        lon = _coord(msg.data[3], msg.data[4], False)
        t, q = self._stamp(msg.data[0], host_rx_ns)
        alt_m = _float(alt)
        if alt_m is not None:
            self._alt = alt_m
        out.append(GnssFix(self.sensor, t, lat, lon, self._alt if alt_m is None else alt_m,
                           quality, int(sats or 0), _nan(_float(hdop)), q,
                           geoid_sep_m=_nan(_float(geoid)), diff_age_s=_nan(_float(age)),
                           diff_station=station if _STATION.fullmatch(station) else ""))

    def _rmc(self, msg: Any, host_rx_ns: int, out: list[Message]) -> None:
        self._seen["RMC"] = host_rx_ns
        d = msg.data
        date = None
        if len(d) > 8 and len(d[8]) == 6 and d[8].isdigit():
            yy = int(d[8][4:])
            date = dt.date(2000 + yy if yy < 80 else 1900 + yy, int(d[8][2:4]), int(d[8][:2]))
        mode = d[11] if len(d) > 11 else ""
        if d[1] != "A" or mode == "N":
            self.counters["no_fix"] += 1
            if date is not None:  # a void RMC still tells the date
                self._stamp(d[0], host_rx_ns, date)
            return
        lat, lon = _coord(d[2], d[3], True), _coord(d[4], d[5], False)
        t, q = self._stamp(d[0], host_rx_ns, date)
        if not self._recent(("GGA", "GNS"), host_rx_ns):
            quality = _GNS_QUALITY.get(mode, 1)
            out.append(GnssFix(self.sensor, t, lat, lon, self._alt, quality, 0, math.nan, q))
        self._velocity(_float(d[6]), _float(d[7]), t, q, out)

    def _vtg(self, msg: Any, host_rx_ns: int, out: list[Message]) -> None:
        if self._recent(("RMC",), host_rx_ns):
            return
        d = msg.data
        if len(d) > 8 and d[8] == "N":
            self.counters["no_fix"] += 1
            return
        knots = _float(d[4])
        kmh = _float(d[6]) if len(d) > 6 else None
        if knots is None and kmh is not None:
            knots = kmh / 1.852
        t, q = self._untimed(host_rx_ns)
        self._velocity(knots, _float(d[0]), t, q, out)

    def _velocity(self, knots: float | None, cog_deg: float | None, t: int, q: TimeQuality,
                  out: list[Message]) -> None:
        if knots is None:
            return
        cog = math.nan if cog_deg is None else math.radians(cog_deg % 360.0)
        out.append(Velocity(self.sensor, t, knots * KNOT, cog, q))

    def _zda(self, msg: Any, host_rx_ns: int, out: list[Message]) -> None:
        d = msg.data
        if not (d[0] and d[1] and d[2] and d[3]):  # receivers send empty ZDAs before a fix
            return
        self._stamp(d[0], host_rx_ns, dt.date(int(d[3]), int(d[2]), int(d[1])))

    def _hdt(self, msg: Any, host_rx_ns: int, out: list[Message]) -> None:
        self._heading(_float(msg.data[0]), host_rx_ns, out)

    def _ths(self, fields: list[str], host_rx_ns: int, out: list[Message]) -> None:
        valid = len(fields) > 2 and fields[2] in ("A", "E", "M", "S")
        self._heading(_float(fields[1]) if valid else None, host_rx_ns, out)

    def _heading(self, deg: float | None, host_rx_ns: int, out: list[Message],
                 source: AttitudeSource | None = None) -> None:
        if deg is None:
            self.counters["no_heading"] += 1
            return
        t, q = self._untimed(host_rx_ns)
        out.append(Attitude(self.sensor, t, _heading_rad(deg), time_quality=q,
                            source=source or self._source()))

    def _source(self) -> AttitudeSource:
        return TALKER_SOURCE.get(self._talker, "unknown")

    def _hdg(self, fields: list[str], host_rx_ns: int, out: list[Message]) -> None:
        """``HDG,magnetic,deviation,E/W,variation,E/W``: true = magnetic + dev + var."""
        mag = _float(_at(fields, 1))
        if mag is None:
            self.counters["no_heading"] += 1
            return
        dev = _signed(_at(fields, 2), _at(fields, 3))
        var = _signed(_at(fields, 4), _at(fields, 5))
        self._magnetic(mag + (dev or 0.0), var, host_rx_ns, out)

    def _hdm(self, fields: list[str], host_rx_ns: int, out: list[Message]) -> None:
        """``HDM,magnetic,M``."""
        mag = _float(_at(fields, 1))
        if mag is None:
            self.counters["no_heading"] += 1
            return
        self._magnetic(mag, None, host_rx_ns, out)

    def _magnetic(self, mag: float, var: float | None, host_rx_ns: int,
                  out: list[Message]) -> None:
        _heading_rad(mag)  # range check
        self.magnetic_heading_deg = mag
        if var is None:
            var = self.magnetic_variation_deg
        if var is None:
            self.counters["magnetic_heading"] += 1  # no variation: not a true heading
            return
        self._heading((mag + var) % 360.0, host_rx_ns, out, "compass")

    def _rot(self, fields: list[str], host_rx_ns: int, out: list[Message]) -> None:
        """``ROT,deg_per_min,A``: negative turns to port, as the body yaw rate."""
        rate = _float(_at(fields, 1))
        if rate is None or _at(fields, 2) != "A":
            self.counters["invalid_rot"] += 1
            return
        t, q = self._untimed(host_rx_ns)
        out.append(Attitude(self.sensor, t, math.nan, time_quality=q,
                            yaw_rate_rps=math.radians(rate) / 60.0, source=self._source()))

    def _xdr(self, fields: list[str], host_rx_ns: int, out: list[Message]) -> None:
        """Quadruples ``type,value,unit,name``: angular (A) ones in degrees named PTCH/PITCH
        or ROLL/HEEL give pitch and roll (gpsd reads pypilot's this way)."""
        roll = pitch = None
        for i in range(1, len(fields) - 3, 4):
            kind, value, unit, name = fields[i:i + 4]
            if kind != "A" or unit != "D" or value == "":
                continue
            if name.upper() in XDR_PITCH:
                pitch = _angle(value, 90.0)
            elif name.upper() in XDR_ROLL:
                roll = _angle(value, 180.0)
        if roll is None and pitch is None:
            self.counters["xdr_unused"] += 1
            return
        t, q = self._untimed(host_rx_ns)
        out.append(Attitude(self.sensor, t, math.nan, roll, pitch, q, source="imu"))

    def _pashr(self, fields: list[str], host_rx_ns: int, out: list[Message]) -> None:
        """``PASHR,hhmmss.ss,heading,T,roll,pitch,heave,roll_acc,pitch_acc,heading_acc,
        aiding,ins``: the attitude form, told from Ashtech's ``PASHR,<type>,...`` by the T in
        field 3 (as gpsd's processPASHR does). Roll positive starboard down, pitch bow up."""
        if _at(fields, 3) != "T":
            self.counters["ignored"] += 1  # Ashtech's PASHR,POS / ,ACK / ... replies
            return
        heading = _float(_at(fields, 2))
        roll, pitch = _at(fields, 4), _at(fields, 5)
        r = _angle(roll, 180.0) if roll else None
        pt = _angle(pitch, 90.0) if pitch else None
        if heading is None and r is None and pt is None:
            self.counters["no_heading"] += 1
            return
        h = math.nan if heading is None else _heading_rad(heading)
        if fields[1]:
            t, q = self._stamp(fields[1], host_rx_ns)
        else:
            t, q = self._untimed(host_rx_ns)
        out.append(Attitude(self.sensor, t, h, r, pt, q, source="ins"))


def _heading_rad(deg: float) -> float:
    if not 0.0 <= deg <= 360.0:
        raise ValueError(f"heading {deg} out of range")
    return math.radians(deg % 360.0)


def _angle(text: str, limit: float) -> float:
    """A roll/pitch field in degrees -> radians, within +-limit."""
    value = _float(text)
    if value is None or abs(value) > limit:
        raise ValueError(f"angle {text!r} out of range")
    return math.radians(value)


def _signed(text: str, hemi: str) -> float | None:
    """A deviation/variation with its E/W: E positive; None when empty."""
    value = _float(text)
    if value is None:
        return None
    if hemi not in ("E", "W") or not 0.0 <= value <= 180.0:
        raise ValueError(f"bad variation {text!r} {hemi!r}")
    return -value if hemi == "W" else value


class NmeaDecoder:
    """The driver's Decoder: stream "nmea", one UDP datagram or one serial read a payload.

    A datagram is a whole unit (an unterminated last sentence is flushed); serial reads
    are pieces of one byte stream, so a sentence may span several.
    """

    def __init__(self, parser: NmeaStreamParser, datagrams: bool) -> None:
        self.parser = parser
        self.datagrams = datagrams
        self._pps: Any = None

    def feed(self, stream: str, payload: bytes, rx_ns: int) -> list[Message]:
        counters = self.parser.counters
        if stream == "pps":  # the receiver's PPS assert file, as recorded
            if self._pps is None:
                from drivers.pps.sysfs import PpsDecoder

                self._pps = PpsDecoder(self.parser.sensor, counters)
            return list(self._pps.feed("assert", payload, rx_ns))
        if stream != "nmea":
            counters["unknown_stream"] += 1
            return []
        counters["bytes"] += len(payload)
        return self.parser.feed(payload, rx_ns, final=self.datagrams)


class NmeaGnssDriver(Driver):
    """Publishes what an NMEA 0183 receiver says, from UDP or a serial port."""

    streams: tuple[str, ...] = ("nmea",)  # and "pps" when the receiver's PPS is configured

    def __init__(self, spec: SensorSpec) -> None:
        super().__init__(spec)
        opts = spec.options
        assert isinstance(opts, NmeaGnssOptions)
        self.options = opts
        if opts.pps:
            self.streams = ("nmea", "pps")
        self.decoder = self.make_decoder()

    def make_decoder(self) -> NmeaDecoder:
        """A fresh parser (counting into this driver's counters) for this receiver's link."""
        opts = self.options
        parser = NmeaStreamParser(self.name, self.counters,
                                  require_checksum=opts.require_checksum,
                                  talkers=opts.talkers,
                                  clock_tolerance_s=opts.clock_tolerance_s,
                                  magnetic_variation_deg=opts.magnetic_variation_deg)
        return NmeaDecoder(parser, datagrams=opts.listen is not None)

    @property
    def parser(self) -> NmeaStreamParser:
        return self.decoder.parser

    def status(self) -> dict[str, Any]:
        status = super().status()
        if self.parser.magnetic_heading_deg is not None:
            status["magnetic_heading_deg"] = self.parser.magnetic_heading_deg
        return status

    async def run(self, publish: Publish) -> None:
        self.decoder = self.make_decoder()  # a restart starts from a clean stream
        self.decoder.parser.timebase = self.timebase
        pps = (asyncio.create_task(self._run_pps(publish), name=f"{self.name}:pps")
               if self.options.pps else None)
        try:
            if self.options.listen is not None:
                await self._run_udp(publish, self.options.listen)
            else:
                assert self.options.port is not None
                await self._run_serial(publish, self.options.port)
        finally:
            if pps is not None:
                pps.cancel()

    async def _run_pps(self, publish: Publish) -> None:
        """The receiver's PPS edges beside its sentences. A PPS file that cannot be read or
        goes away is counted and retried with backoff; the sentences keep flowing (the clock
        model holds over meanwhile)."""
        from drivers.pps.driver import PpsOptions, follow_assert
        from drivers.pps.sysfs import PpsDecoder

        assert self.options.pps is not None
        path = PpsOptions(device=self.options.pps,
                          assert_path=self.options.pps_assert_path).path()
        self.notes["pps_assert_path"] = str(path)
        decoder = PpsDecoder(self.name, self.counters)
        backoff = 1.0

        def on_edge(data: bytes, rx: int) -> None:
            nonlocal backoff
            backoff = 1.0
            self.raw("pps", data, rx)
            for msg in decoder.feed("assert", data, rx):
                publish(msg)
                self.mark_published()

        while True:
            try:
                await follow_assert(self.name, path, 0.05, decoder, on_edge)
            except DriverError as err:  # DeviceOpenError included
                self.counters["pps_lost"] += 1
                if self.counters["pps_lost"] == 1:
                    _LOG.warning("%s; retrying every %.0f s at most", err, PPS_RETRY_MAX_S)
            await asyncio.sleep(backoff)
            backoff = min(2 * backoff, PPS_RETRY_MAX_S)

    def _deliver(self, data: bytes, host_rx_ns: int, publish: Publish) -> None:
        self.raw("nmea", data, host_rx_ns)
        for msg in self.decoder.feed("nmea", data, host_rx_ns):
            publish(msg)
            self.mark_published()

    async def _run_udp(self, publish: Publish, listen: str) -> None:
        async with udp_listener(self.name, listen, DEFAULT_UDP_PORT,
                                lambda data, t: self._deliver(data, t, publish),
                                self.counters, self.notes, rcvbuf=64 * 1024):
            await asyncio.get_running_loop().create_future()  # until cancelled

    async def _run_serial(self, publish: Publish, port: str) -> None:
        failed: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        with serial_reader(self.name, port, self.options.baud,
                           lambda data, t: self._deliver(data, t, publish), fail_once(failed)):
            self.notes["port"] = port
            await failed


@hookimpl
def edge_register_drivers(catalog: Any) -> None:
    catalog.add("nmea_gnss", NmeaGnssDriver, options=NmeaGnssOptions,
                summary="NMEA 0183 GNSS receiver / heading sensor over UDP or serial")
