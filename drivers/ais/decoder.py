"""AIS receiver output (``!AIVDM`` / ``!AIVDO``, NMEA 0183 / IEC 61162-1) -> AisPicture.

Bytes in, pictures out, no I/O (live and replay share it). The stream is cut into lines,
NMEA 4 tag blocks (``\\s:...*hh\\``) are stripped, checksums checked, other sentences counted
and ignored; the parts of a multi-part message are put together by (sentence, fragment count,
sequential id, channel) and decoded with pyais. Parts that never complete are dropped after
``fragment_timeout_s`` (``fragments_lost``).

Error policy (as pyubx2's reader: say what kind, never raise): every problem is one counter
kind (``garbage``, ``bad_checksum``, ``missing_checksum``, ``malformed``, ``fragments_lost``,
``unsupported_type``, ``decode_errors``, ``no_position``, ...), logged once per kind at
warning and counted after that; nothing a receiver sends raises out of :meth:`feed`.

Time: AIS carries only the UTC second of a position (``second``). A report is received at host
time ``rx`` (on the clock model's UTC when the daemon has one, TimeQuality.HOST); its position
is dated at the start of the UTC second it names, the latest such second at or before ``rx``
when it lies within ``max_latency_s`` (a transponder's GNSS fix is taken on the whole second
and sent in a slot up to a few seconds later), else at ``rx``.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, cast

from pyais.exceptions import AISBaseException, UnknownMessageException
from pyais.messages import NMEAMessage

from edge.messages import AisPicture, AisVessel, Message, TimeQuality
from edge.timebase import ClockModel

_LOG = logging.getLogger(__name__)

NS = 1_000_000_000
KNOT = 1852.0 / 3600.0
MAX_LINE = 200  # the standard says 82; receivers with tag blocks send more
POSITION_TYPES = frozenset({1, 2, 3, 18, 19, 27})
STATIC_TYPES = frozenset({5, 19, 24})
CLASS_A = frozenset({1, 2, 3})

# (fragment count, sequential id, channel) and the sentence kind: what puts parts together
GroupKey = tuple[str, int, str, str]
OnDecoded = Callable[[Any, tuple[str, ...], int], None]


def nmea_checksum(body: str) -> str:
    """XOR of the characters between the start character and ``*``, two hex digits."""
    x = 0
    for ch in body.encode("ascii"):
        x ^= ch
    return f"{x:02X}"


@dataclass(frozen=True)
class Position:
    """What a position report (types 1/2/3/18/19/27) says, in SI units; nan: not available."""

    lat_deg: float
    lon_deg: float
    sog_mps: float
    cog_rad: float
    heading_rad: float
    nav_status: int
    second: int


def position_of(msg: Any) -> Position | None:
    """The SI position of a decoded pyais position report; None when it has no position
    (latitude 91 / longitude 181, the 'not available' values, or out of range).

    Not available: speed 102.3 kn (63 kn for type 27), course 360 deg (511 for type 27),
    heading 511, second 60 or more (61-63: manual, dead reckoning, inoperative)."""
    lat, lon = float(msg.lat), float(msg.lon)
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
        return None
    t = int(msg.msg_type)
    speed, course = float(msg.speed), float(msg.course)
    if t == 27:
        sog = math.nan if speed >= 63 else speed * KNOT
        cog = math.nan if course >= 360 else math.radians(course)
        heading = math.nan
        second = 60
    else:
        sog = math.nan if speed >= 102.25 else speed * KNOT
        cog = math.nan if course >= 360.0 else math.radians(course)
        hdg = int(msg.heading)
        heading = math.nan if hdg >= 360 else math.radians(hdg)
        second = int(msg.second)
    status = int(getattr(msg, "status", 15)) if t in CLASS_A or t == 27 else 15
    return Position(lat, lon, sog, cog, heading, status, second)


@dataclass(frozen=True)
class Static:
    """What a static report (type 5, 19, 24 part A or B) says; None: not in this report."""

    name: str | None = None
    ship_type: int | None = None
    length_m: float | None = None
    width_m: float | None = None
    to_bow_m: float | None = None  # the antenna's (the reported position's) place on the hull
    to_port_m: float | None = None
    part: str = ""  # "5", "19", "24A", "24B": which static sentence slot it fills


def static_of(msg: Any) -> Static | None:
    """Name, ship type and dimensions (to_bow + to_stern, to_port + to_starboard; 0: not
    known) of a type 5 / 19 / 24 message; None for other types."""
    t = int(msg.msg_type)
    if t not in STATIC_TYPES:
        return None
    if t == 24 and int(msg.partno) == 0:
        return Static(name=_text(msg.shipname), part="24A")
    if t == 24 and int(msg.partno) != 1:
        return None
    name = None if t == 24 else _text(msg.shipname)
    length = width = to_bow = to_port = None
    # a type 24B of an auxiliary craft (MMSI 98MIDxxxx) carries its mother ship's MMSI there
    if not (t == 24 and 980_000_000 <= int(msg.mmsi) < 990_000_000):
        length = float(int(msg.to_bow) + int(msg.to_stern))
        width = float(int(msg.to_port) + int(msg.to_starboard))
        if int(msg.to_bow) and int(msg.to_stern):  # both known (M.1371: 0 = not available)
            to_bow = float(int(msg.to_bow))
        if int(msg.to_port) and int(msg.to_starboard):
            to_port = float(int(msg.to_port))
    return Static(name=name, ship_type=int(msg.ship_type), length_m=length, width_m=width,
                  to_bow_m=to_bow, to_port_m=to_port, part={5: "5", 19: "19", 24: "24B"}[t])


def _text(value: Any) -> str:
    """AIS six-bit text: '@' pads, trailing blanks dropped."""
    return str(value or "").replace("@", " ").strip()


def report_time(rx_utc_ns: int, second: int, max_latency_s: float) -> tuple[int, bool]:
    """(time the position describes, whether ``second`` dated it): the start of the latest UTC
    second numbered ``second`` at or before ``rx_utc_ns``, if at most ``max_latency_s`` back;
    else the reception time."""
    if not 0 <= second <= 59:
        return rx_utc_ns, False
    start = rx_utc_ns - rx_utc_ns % NS
    back = ((rx_utc_ns // NS) % 60 - second) % 60
    if back > max_latency_s:
        return rx_utc_ns, False
    return start - back * NS, True


@dataclass
class _Group:
    first_rx_ns: int
    count: int
    parts: dict[int, str] = field(default_factory=dict)


class FragmentAssembler:
    """Puts the parts of multi-part sentences together; counts what never completes."""

    def __init__(self, counters: Counter[str], timeout_s: float,
                 on_problem: Callable[[str, str], None]) -> None:
        self.counters = counters
        self.timeout_ns = int(timeout_s * NS)
        self._problem = on_problem
        self._groups: dict[GroupKey, _Group] = {}

    def add(self, key: GroupKey, count: int, number: int, line: str,
            rx_ns: int) -> tuple[str, ...] | None:
        """The whole message's sentences once ``line`` completes it, else None."""
        if count == 1:
            return (line,)
        group = self._groups.get(key)
        if group is not None and (number in group.parts or number == 1):
            # a new message reuses the id before the old one completed: the old one lost parts
            self._lose(key, group, "a new message reused its sequential id")
            group = None
        if group is None:
            if number != 1:  # its first part never came
                self._problem("fragments_lost", f"part {number}/{count} without part 1")
                return None
            group = self._groups[key] = _Group(rx_ns, count)
        group.parts[number] = line
        if len(group.parts) < count:
            return None
        del self._groups[key]
        return tuple(group.parts[i] for i in range(1, count + 1))

    def expire(self, now_ns: int) -> None:
        """Drop groups older than the timeout (counted ``fragments_lost``)."""
        for key, group in list(self._groups.items()):
            if now_ns - group.first_rx_ns > self.timeout_ns:
                self._lose(key, group, f"incomplete after {self.timeout_ns / NS:g} s")

    def _lose(self, key: GroupKey, group: _Group, why: str) -> None:
        del self._groups[key]
        self._problem("fragments_lost", f"{len(group.parts)} of {group.count} parts: {why}")

    @property
    def pending(self) -> int:
        return len(self._groups)


@dataclass
class _Entry:
    """One vessel's latest position and static data."""

    mmsi: int
    heard_ns: int = 0  # host UTC of its latest message of any kind
    pos_heard_ns: int = 0
    vessel: AisVessel | None = None  # from its latest position report (static merged on use)
    pos_sentences: tuple[str, ...] = ()
    name: str = ""
    ship_type: int = 0
    length_m: float = 0.0
    width_m: float = 0.0
    to_bow_m: float = math.nan
    to_port_m: float = math.nan
    static_sentences: dict[str, tuple[str, ...]] = field(default_factory=dict)


class AisDecoder:
    """The driver's Decoder (stream "nmea"): bytes -> AisPicture, one per position report at
    most ``max_rate_hz``; :meth:`poll` (called by the live driver on a timer) expires
    fragments and vessels and publishes the idle pictures."""

    def __init__(self, sensor: str, counters: Counter[str] | None = None, *,
                 datagrams: bool = True, fragment_timeout_s: float = 2.0,
                 expire_s: float = 360.0, expire_moving_s: float = 90.0,
                 moving_mps: float = 1.0, static_keep_s: float = 1800.0,
                 max_rate_hz: float = 5.0, idle_publish_s: float = 0.25,
                 silence_s: float = 60.0, max_latency_s: float = 10.0,
                 keep_own_ship: bool = False, max_vessels: int = 2000) -> None:
        self.sensor = sensor
        self.counters: Counter[str] = Counter() if counters is None else counters
        self.datagrams = datagrams
        self.expire_ns = int(expire_s * NS)
        self.expire_moving_ns = int(expire_moving_s * NS)
        self.moving_mps = moving_mps
        self.static_keep_ns = int(static_keep_s * NS)
        self.min_interval_ns = int(NS / max_rate_hz)
        self.idle_ns = int(idle_publish_s * NS)
        self.silence_ns = int(silence_s * NS)
        self.max_latency_s = max_latency_s
        self.keep_own_ship = keep_own_ship
        self.max_vessels = max_vessels
        self.timebase: ClockModel | None = None  # the daemon's clock model, when it has one
        self.on_decoded: OnDecoded | None = None  # (pyais message, sentences, rx_ns): tests
        self.own: AisVessel | None = None  # the own ship's latest !AIVDO position
        self.assembler = FragmentAssembler(self.counters, fragment_timeout_s, self._problem)
        self.vessels: dict[int, _Entry] = {}
        self._tail = b""
        self._logged: set[str] = set()
        self._dirty = False
        self._last_pub_ns: int | None = None
        self._last_rx_ns: int | None = None

    # --- the Decoder protocol -----------------------------------------------------------

    def feed(self, stream: str, payload: bytes, rx_ns: int) -> list[Message]:
        """A UDP datagram (whole lines) or a serial read (a piece of the stream)."""
        if stream != "nmea":
            self.counters["unknown_stream"] += 1
            return []
        self.counters["bytes"] += len(payload)
        self._last_rx_ns = rx_ns
        buf = self._tail + payload
        lines = buf.replace(b"\r", b"\n").split(b"\n")
        self._tail = b"" if self.datagrams else lines.pop()
        if len(self._tail) > MAX_LINE:
            self._problem("overlong", f"{len(self._tail)} bytes without a line end")
            self._tail = b""
        utc = self._utc(rx_ns)
        self.assembler.expire(rx_ns)
        for line in lines:
            if line.strip():
                self._line(line.strip(), rx_ns, utc)
        return self._publish(rx_ns, force=False)

    def poll(self, now_ns: int) -> list[Message]:
        """Timer work at host time ``now_ns``: lost fragments, expired vessels, the latest-wins
        picture held back by the rate limit, and an idle picture while the receiver talks."""
        self.assembler.expire(now_ns)
        alive = self._last_rx_ns is not None and now_ns - self._last_rx_ns <= self.silence_ns
        idle = alive and (self._last_pub_ns is None
                          or now_ns - self._last_pub_ns >= self.idle_ns)
        return self._publish(now_ns, force=idle)

    # --- lines --------------------------------------------------------------------------

    def _line(self, raw: bytes, rx_ns: int, utc: int) -> None:
        if raw.startswith(b"\\"):  # an NMEA 4 tag block before the sentence
            end = raw.find(b"\\", 1)
            if end < 0:
                self._problem("garbage", "an unterminated tag block")
                return
            self.counters["tag_blocks"] += 1
            raw = raw[end + 1:]
        start = min((i for i in (raw.find(b"!"), raw.find(b"$")) if i >= 0), default=-1)
        if start < 0:
            self._problem("garbage", f"no sentence in {raw[:40]!r}")
            return
        if start > 0:
            self.counters["garbage_bytes"] += start
            raw = raw[start:]
        if len(raw) > MAX_LINE:
            self._problem("overlong", f"a {len(raw)}-byte sentence")
            return
        try:
            text = raw.decode("ascii")
        except UnicodeDecodeError:
            self._problem("garbage", f"non-ASCII bytes in {raw[:40]!r}")
            return
        if not text.isprintable():
            self._problem("garbage", f"unprintable characters in {text[:40]!r}")
            return
        if text[0] == "$":
            self.counters["other_sentences"] += 1  # own-ship GGA/RMC/HDT... of a transponder
            return
        star = text.rfind("*")
        if star < 0:
            self._problem("missing_checksum", text[:40])
            return
        body, given = text[1:star], text[star + 1:star + 3]
        if given.upper() != nmea_checksum(body):
            self._problem("bad_checksum", text[:60])
            return
        fields = body.split(",")
        kind = fields[0][2:]
        if len(fields[0]) != 5 or kind not in ("VDM", "VDO"):
            self.counters["other_sentences"] += 1  # !AIABK, !AIALR, ...
            return
        if len(fields) != 7:
            self._problem("malformed", f"{len(fields)} fields in {text[:60]}")
            return
        count_s, number_s, seq, channel = fields[1:5]
        if not (count_s.isdigit() and number_s.isdigit() and (seq == "" or seq.isdigit())):
            self._problem("malformed", text[:60])
            return
        count, number = int(count_s), int(number_s)
        if not 1 <= number <= count <= 9:
            self._problem("malformed", f"part {number} of {count}")
            return
        self.counters["sentences"] += 1
        key = (kind, count, seq, channel)
        whole = self.assembler.add(key, count, number, text, rx_ns)
        if whole is not None:
            self._message(kind, whole, rx_ns, utc)

    # --- messages -----------------------------------------------------------------------

    def _message(self, kind: str, sentences: tuple[str, ...], rx_ns: int, utc: int) -> None:
        try:
            parts = [NMEAMessage(s.encode("ascii")) for s in sentences]
            nmea = parts[0] if len(parts) == 1 else NMEAMessage.assemble_from_iterable(parts)
            msg = nmea.decode()
        except UnknownMessageException as err:
            self._problem("unsupported_type", str(err))
            return
        except (AISBaseException, ValueError, IndexError, KeyError, TypeError) as err:
            self._problem("decode_errors", f"{err!r} in {sentences[0][:60]}")
            return
        try:
            t = int(msg.msg_type)
            self.counters[f"type_{t}"] += 1
            if self.on_decoded is not None:
                self.on_decoded(msg, sentences, rx_ns)
            if kind == "VDO":
                self._own(msg, sentences, utc)
                return
            pos, static = (position_of(msg) if t in POSITION_TYPES else None), static_of(msg)
            if t not in POSITION_TYPES and static is None:
                self.counters["unused_types"] += 1  # base stations, AtoN, safety text, ...
                return
            entry = self._entry(int(msg.mmsi), utc)
            if static is not None:
                self._static(entry, static, sentences)
            if t in POSITION_TYPES:
                if pos is None:
                    self._problem("no_position", f"MMSI {int(msg.mmsi)} type {t}")
                    return
                self._position(entry, t, pos, sentences, utc)
        except (AttributeError, ValueError, TypeError, KeyError) as err:
            self._problem("decode_errors", f"{err!r} in {sentences[0][:60]}")

    def _entry(self, mmsi: int, utc: int) -> _Entry:
        entry = self.vessels.get(mmsi)
        if entry is None:
            if len(self.vessels) >= self.max_vessels:
                oldest = min(self.vessels.values(), key=lambda e: e.heard_ns)
                del self.vessels[oldest.mmsi]
                self.counters["table_full"] += 1
            entry = self.vessels[mmsi] = _Entry(mmsi)
        entry.heard_ns = utc
        return entry

    def _static(self, entry: _Entry, s: Static, sentences: tuple[str, ...]) -> None:
        self.counters["static_reports"] += 1
        if s.name:
            entry.name = s.name
        if s.ship_type is not None:
            entry.ship_type = s.ship_type
        if s.length_m:
            entry.length_m = s.length_m
        if s.width_m:
            entry.width_m = s.width_m
        if s.length_m:  # a new length comes with its own antenna place (or none known)
            entry.to_bow_m = s.to_bow_m if s.to_bow_m is not None else math.nan
        if s.width_m:
            entry.to_port_m = s.to_port_m if s.to_port_m is not None else math.nan
        if s.part != "19":  # a type 19 is the position report too: kept as that
            entry.static_sentences[s.part] = sentences
        if entry.vessel is not None:
            self._dirty = True

    def _dated(self, pos: Position, utc: int) -> int:
        t, dated = report_time(utc, pos.second, self.max_latency_s)
        if not dated and pos.second <= 59:
            self.counters["second_implausible"] += 1
        return t

    def _position(self, entry: _Entry, msg_type: int, pos: Position,
                  sentences: tuple[str, ...], utc: int) -> None:
        self.counters["position_reports"] += 1
        entry.pos_heard_ns = utc
        entry.pos_sentences = sentences
        entry.vessel = AisVessel(entry.mmsi, self._dated(pos, utc), pos.lat_deg, pos.lon_deg,
                                 pos.sog_mps, pos.cog_rad, pos.heading_rad,
                                 msg_type=msg_type, nav_status=pos.nav_status,
                                 second=pos.second)
        self._dirty = True

    def _own(self, msg: Any, sentences: tuple[str, ...], utc: int) -> None:
        self.counters["own_ship"] += 1  # !AIVDO: our own transponder, never a target
        t = int(msg.msg_type)
        if not self.keep_own_ship or t not in POSITION_TYPES:
            return
        pos = position_of(msg)
        if pos is not None:
            self.own = AisVessel(int(msg.mmsi), self._dated(pos, utc), pos.lat_deg,
                                 pos.lon_deg, pos.sog_mps, pos.cog_rad, pos.heading_rad,
                                 msg_type=t, nav_status=pos.nav_status, second=pos.second,
                                 sentences=sentences)

    # --- pictures -----------------------------------------------------------------------

    def _expire(self, utc: int) -> None:
        for mmsi, e in list(self.vessels.items()):
            v = e.vessel
            if v is not None:
                moving = math.isfinite(v.sog_mps) and v.sog_mps > self.moving_mps
                if utc - e.pos_heard_ns > (self.expire_moving_ns if moving else self.expire_ns):
                    e.vessel = None
                    self.counters["expired"] += 1
                    self._dirty = True
            if e.vessel is None and utc - e.heard_ns > self.static_keep_ns:
                del self.vessels[mmsi]

    def picture(self, utc: int) -> AisPicture:
        """Every vessel with a position, as heard, with its static data merged in."""
        vessels = []
        for e in self.vessels.values():
            if e.vessel is None:
                continue
            static = tuple(s for part in ("5", "24A", "24B") for s in
                           e.static_sentences.get(part, ()))
            vessels.append(dataclasses.replace(
                e.vessel, name=e.name, ship_type=e.ship_type, length_m=e.length_m,
                width_m=e.width_m, to_bow_m=e.to_bow_m, to_port_m=e.to_port_m,
                sentences=e.pos_sentences + static))
        return AisPicture(self.sensor, utc, tuple(vessels), TimeQuality.HOST)

    def _publish(self, now_ns: int, force: bool) -> list[Message]:
        utc = self._utc(now_ns)
        self._expire(utc)
        due = self._last_pub_ns is None or now_ns - self._last_pub_ns >= self.min_interval_ns
        if not (force or (self._dirty and due)):
            return []
        self._dirty = False
        self._last_pub_ns = now_ns
        self.counters["pictures"] += 1
        # a registered kind ("ais"), routed like edge's own messages; the Message union does
        # not list it
        return [cast(Message, self.picture(utc))]

    def _utc(self, host_ns: int) -> int:
        return self.timebase.to_utc(host_ns) if self.timebase is not None else host_ns

    def _problem(self, kind: str, detail: str) -> None:
        self.counters[kind] += 1
        if kind not in self._logged:
            self._logged.add(kind)
            _LOG.warning("%s: %s (%s); further ones are only counted", self.sensor,
                         kind.replace("_", " "), detail)
