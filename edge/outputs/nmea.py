"""NMEA 0183 encoders: tracked targets (TTM, TLL) and own ship (GGA, RMC, HDT, OSD).

Sentences come back without CR LF (the transport adds it). Each one carries a checksum and,
with its CR LF, stays within the standard's 82 characters; target names are shortened to
fit. Positions carry 5 decimals of minutes (about 2 cm), bearings 2 decimals of a degree,
distances 3 decimals of a nautical mile (about 2 m). TTM uses the 15-field form with UTC,
true bearing and course, and nautical miles and knots, which is what OpenCPN reads; its
CPA (NM) and TCPA (minutes, negative once past) come from the target (empty when not
known). A target associated with an AIS vessel is named by its AIS ship name.

Synthetic AIS (for plotters and Signal K servers that show AIS and not TTM) is encoded by
:mod:`edge.outputs.ais`.
"""

from __future__ import annotations

import math
import time

from edge.messages import NavState, Target

MAX_LEN = 82  # including CR LF
NM = 1852.0
KNOT = NM / 3600.0
NAME_MAX = 20  # OpenCPN keeps up to 20 characters of a target name
_NS = 1_000_000_000


def checksum(body: str) -> str:
    """XOR of the characters between the start character and ``*``, two upper-case hex."""
    c = 0
    for b in body.encode("ascii"):
        c ^= b
    return f"{c:02X}"


def sentence(body: str, start: str = "$") -> str:
    """``$body*hh``; raises ValueError when it would not fit 82 characters with CR LF."""
    s = f"{start}{body}*{checksum(body)}"
    if len(s) + 2 > MAX_LEN:
        raise ValueError(f"NMEA sentence of {len(s) + 2} characters > {MAX_LEN}: {s}")
    return s


def _ddmm(value: float, deg_digits: int, decimals: int) -> str:
    scale = 10 ** decimals
    total = round(abs(value) * 60.0 * scale)  # whole units of 10^-decimals minutes
    deg, minutes = divmod(total, 60 * scale)
    whole, frac = divmod(minutes, scale)
    return f"{deg:0{deg_digits}d}{whole:02d}.{frac:0{decimals}d}"


def format_lat(deg: float, decimals: int = 5) -> tuple[str, str]:
    """Latitude as (``ddmm.mmmmm``, ``N``/``S``)."""
    return _ddmm(deg, 2, decimals), "N" if deg >= 0 else "S"


def format_lon(deg: float, decimals: int = 5) -> tuple[str, str]:
    """Longitude as (``dddmm.mmmmm``, ``E``/``W``), wrapped into [-180, 180)."""
    deg = (deg + 180.0) % 360.0 - 180.0
    return _ddmm(deg, 3, decimals), "E" if deg >= 0 else "W"


def utc_hms(t_ns: int) -> str:
    """``hhmmss.ss`` of a UTC time in nanoseconds (truncated to centiseconds)."""
    cs = t_ns // 10_000_000
    secs, centi = divmod(cs, 100)
    tm = time.gmtime(secs)
    return f"{tm.tm_hour:02d}{tm.tm_min:02d}{tm.tm_sec:02d}.{centi:02d}"


def utc_date(t_ns: int) -> str:
    """``ddmmyy`` of a UTC time in nanoseconds."""
    tm = time.gmtime(t_ns // _NS)
    return f"{tm.tm_mday:02d}{tm.tm_mon:02d}{tm.tm_year % 100:02d}"


def _deg(rad: float, decimals: int = 1) -> str:
    """A direction in degrees within [0, 360), as text ('' when not finite)."""
    if not math.isfinite(rad):
        return ""
    text = f"{math.degrees(rad) % 360.0:.{decimals}f}"
    return f"{0.0:.{decimals}f}" if float(text) >= 360.0 else text


def _num(value: float, decimals: int) -> str:
    return f"{value:.{decimals}f}" if math.isfinite(value) else ""


# NMEA 0183 reserves these in a field (delimiters, start characters, checksum, escapes)
_RESERVED = frozenset("$*,!\\^~")


def clean_text(text: str) -> str:
    """``text`` upper case, printable ASCII without NMEA's reserved characters; AIS padding
    (``@``) and surrounding blanks removed, runs of blanks made one."""
    out = "".join(ch for ch in text.upper().replace("@", " ")
                  if " " <= ch <= "~" and ch not in _RESERVED)
    return " ".join(out.split())


def target_name(target: Target) -> str:
    """The AIS ship name (cleaned: :func:`clean_text`, at most 20 characters) when the
    target carries an AIS identity (``mmsi``) with a name; else ``CLASSNAME`` + track id,
    upper case, letters and digits only, at most 20 chars; a camera-only target (range from
    where its box meets the sea, metres uncertain) is ``CAM`` + that, so the plotter's
    operator knows what kind of fix it is."""
    if target.mmsi:
        name = clean_text(target.ship_name)[:NAME_MAX].rstrip()
        if name:
            return name
    cls = "".join(ch for ch in target.class_name.upper() if ch.isascii() and ch.isalnum())
    if target.source == "camera":
        cls = "CAM" + cls
    tid = str(target.track_id)
    return (cls[:max(0, NAME_MAX - len(tid))] + tid)[-NAME_MAX:]


def _fit_name(template: str, name: str) -> str:
    """``template`` with ``{name}`` filled by as much of ``name`` as keeps it within limits.

    The class part is shortened first so the track id survives.
    """
    room = MAX_LEN - len(f"${template}*hh") - 2 + len("{name}")
    if len(name) > room:
        digits = len(name) - len(name.rstrip("0123456789"))
        cls, tid = name[:len(name) - digits], name[len(name) - digits:]
        name = (cls[:max(0, room - len(tid))] + tid)[:max(0, room)]
    return sentence(template.replace("{name}", name))


def _status(target: Target) -> str:
    return target.status if target.status in ("T", "Q", "L") else "T"


def cpa_nm(target: Target) -> str:
    """TTM field 8: the CPA in nautical miles ('' when not known)."""
    return _short_fixed(target.cpa_m / NM, 3, 1e3)


def tcpa_min(target: Target) -> str:
    """TTM field 9: the time to CPA in minutes, negative once past ('' when not known)."""
    return _short_fixed(target.tcpa_s / 60.0, 2, 1e5)


def _short_fixed(value: float, decimals: int, limit: float) -> str:
    if not (math.isfinite(value) and abs(value) < limit):
        return ""
    text = f"{value:.{decimals}f}"
    return text[1:] if text.startswith("-") and float(text) == 0.0 else text


def ttm(target: Target, t_ns: int, talker: str = "RA") -> str:
    """TTM, 15 fields: true bearing and course, CPA and TCPA, NM and knots, name, status,
    UTC, auto."""
    fields = [
        f"{target.number % 100:02d}",
        _num(target.range_m / NM, 3),
        _deg(target.bearing_rad, 2), "T",
        _num(target.speed_mps / KNOT, 1),
        _deg(target.course_rad, 1), "T",
        cpa_nm(target), tcpa_min(target),  # OpenCPN reads and ignores them (its own CPA)
        "N",
        "{name}",
        _status(target),
        "",  # reference target
        utc_hms(t_ns),
        "A",
    ]
    return _fit_name(f"{talker}TTM," + ",".join(fields), target_name(target))


def tll(target: Target, t_ns: int, talker: str = "RA") -> str:
    """TLL: number, position, name, UTC, status, reference (empty)."""
    lat, ns = format_lat(target.lat_deg)
    lon, ew = format_lon(target.lon_deg)
    fields = [f"{target.number % 100:02d}", lat, ns, lon, ew, "{name}", utc_hms(t_ns),
              _status(target), ""]
    return _fit_name(f"{talker}TLL," + ",".join(fields), target_name(target))


def _short(value: float, decimals: int, limit: float = 1e5) -> str:
    """At most ``decimals`` decimals, trailing zeros dropped ('' when not finite or huge)."""
    if not (math.isfinite(value) and abs(value) < limit):
        return ""
    return str(round(value, decimals))


# GGA precision steps, tried in turn until the sentence fits 82 characters: decimals of
# minutes, of the altitude, of the geoid separation, of HDOP and differential age, and
# whether the geoid and differential fields are sent at all.
_GGA_STEPS = ((5, 2, 3, 2, True), (5, 1, 1, 2, True), (4, 1, 1, 1, True), (4, 1, 1, 1, False))


def _gga_body(nav: NavState, t_ns: int, talker: str,
              step: tuple[int, int, int, int, bool]) -> str:
    pos, alt_dec, geo_dec, dec, extras = step
    lat, ns = format_lat(nav.lat_deg, pos)
    lon, ew = format_lon(nav.lon_deg, pos)
    dead_reckoning = nav.mode == "dead_reckoning"
    fix = nav.fix if nav.valid and not dead_reckoning else None
    quality, sats, hdop, geoid, age, station = ("1" if nav.valid else "0"), "", "", "", "", ""
    if dead_reckoning:
        quality = "6"  # estimated: no satellites in this position, so none are claimed
    elif fix is not None:
        quality = str(min(max(fix.quality, 0), 9))
        sats = f"{fix.num_sats:02d}" if 0 < fix.num_sats < 100 else ""
        hdop = _short(fix.hdop, dec, 100.0)
        if extras:
            geoid = _short(fix.geoid_sep_m, geo_dec, 1e3)
            age, station = _short(fix.diff_age_s, dec, 1e4), fix.diff_station
    return (f"{talker}GGA,{utc_hms(t_ns)},{lat},{ns},{lon},{ew},{quality},{sats},{hdop},"
            f"{_num(nav.alt_m, alt_dec)},M,{geoid},M,{age},{station}")


def gga(nav: NavState, t_ns: int, talker: str = "GP") -> str:
    """GGA of the body origin at ``t_ns``, relaying the receiver's fix (``nav.fix``).

    Fix quality, satellites in use, HDOP, geoid separation and differential age and station
    are the receiver's, as it gave them (an RTK fix goes out as 4); quality 6 (estimated,
    and none of them) while the nav state dead-reckons across a GNSS gap, so the plotter
    keeps drawing own ship and the TTM targets; quality 0 (and none of them) when ``nav`` is
    not valid otherwise, quality 1 when it carries no fix. A sentence that would pass 82 characters
    drops precision (first of the altitude and geoid separation, then 4 decimals of
    minutes, about 20 cm), then the geoid and differential fields.
    """
    for step in _GGA_STEPS:
        body = _gga_body(nav, t_ns, talker, step)
        if len(body) + 6 <= MAX_LEN:  # $, *hh, CR LF
            break
    return sentence(body)


def rmc(nav: NavState, t_ns: int, talker: str = "GP") -> str:
    """RMC (NMEA 2.3, with mode): status A when ``nav.valid``, else V; mode E (estimated)
    in dead reckoning."""
    lat, ns = format_lat(nav.lat_deg)
    lon, ew = format_lon(nav.lon_deg)
    status, mode = ("A", "A") if nav.valid else ("V", "N")
    if nav.mode == "dead_reckoning":
        mode = "E"
    body = (f"{talker}RMC,{utc_hms(t_ns)},{status},{lat},{ns},{lon},{ew},"
            f"{_num(nav.sog_mps / KNOT, 2)},{_deg(nav.cog_rad, 1)},{utc_date(t_ns)},,,{mode}")
    return sentence(body)


def hdt(nav: NavState, talker: str = "HC") -> str:
    """HDT: true heading. Talker HC by default: gpsd 3.22 drops $HE and $RA headings."""
    return sentence(f"{talker}HDT,{_deg(nav.heading_rad, 1)},T")


def osd(nav: NavState, talker: str = "RA") -> str:
    """OSD: heading, course and speed (from positioning), knots."""
    status = "A" if nav.valid else "V"
    body = (f"{talker}OSD,{_deg(nav.heading_rad, 1)},{status},{_deg(nav.cog_rad, 1)},P,"
            f"{_num(nav.sog_mps / KNOT, 1)},P,,,N")
    return sentence(body)
