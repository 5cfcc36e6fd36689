"""Synthetic AIS: tracked targets as ``!AIVDM`` position reports, for plotters that show AIS
and not TTM (Signal K, many MFDs, gpsd clients).

Encoded with pyais (``encode_dict``, sentence type VDM: a VDO is own ship to every plotter),
every field set explicitly: pyais fills an omitted field with odd defaults (maneuver 3,
"reserved"). Type 18 (class B position report, no navigational status) or type 1 (class A,
status 15 "not defined", rate of turn -128 "not available"); type 24 part A carries the name,
part B the ship type (from the class) and the dimensions (from the track's extent).
Heading is 511 (not available: a LiDAR track has a course, not a heading), the time stamp
the UTC second of the send, position accuracy 1 (better than 10 m) while the track's
position sigma is within 10 m. Speed is clipped to AIS's 102.2 kn.

MMSIs: ``mmsi_for(track_id, base, block)`` = ``base + track_id % block``, stable for the
track's life. The default base 199500000 (see :data:`DEFAULT_MMSI_BASE`) is a 9-digit number
whose first three digits, 199, are no country's MID (ships' MIDs run 201..775), so no real
ship station transmits it; it is the pseudo-MID OpenCPN itself gives synthetic targets
(199200000 + n for TTM targets), and the block stays off that exact range so that OpenCPN
does not merge a TTM target and an AIS-out target of the same number into one entry. The
safety ranges (970..979: SART, MOB, EPIRB), aids to navigation (99MIDxxxx), coast stations
(00MID), group calls (0MID), SAR aircraft (111MID) and handhelds (8MID) are refused by
:func:`check_mmsi_block`. Keep synthetic AIS on the local feed: never on a VHF transmitter.
"""

from __future__ import annotations

import math

from pyais import encode_dict

from edge.messages import Target
from edge.outputs.nmea import clean_text

KNOT = 1852.0 / 3600.0
DEFAULT_MMSI_BASE = 199_500_000
DEFAULT_MMSI_BLOCK = 100_000
MAX_SOG_KN = 102.2  # 1022: "102.2 knots or more"
ACCURATE_M = 10.0  # position accuracy flag 1: better than 10 m
# a message's fields, as pyais.encode_dict takes them
Fields = dict[str, str | int | float | bytes | bool]
AIS_NAME_MAX = 20
# the 6-bit AIS character set (ITU-R M.1371 table 47): '@' is padding
_SIXBIT = frozenset("@ABCDEFGHIJKLMNOPQRSTUVWXYZ[\\]^_ !\"#$%&'()*+,-./0123456789:;<=>?")


def check_mmsi_block(base: int, block: int) -> None:
    """Raises ValueError when ``base .. base + block - 1`` is not a block of 9-digit ship-like
    MMSIs clear of the reserved ranges (SART/MOB/EPIRB, AtoN, coast, group, SAR, handheld)."""
    last = base + block - 1
    if block < 1 or base < 100_000_000 or last > 999_999_999:
        raise ValueError(f"MMSI block {base}..{last}: must be 9-digit numbers (100000000.."
                         "999999999)")
    for lo, hi, what in ((970_000_000, 979_999_999, "SART/MOB/EPIRB"),
                         (990_000_000, 999_999_999, "aids to navigation (99MIDxxxx)"),
                         (980_000_000, 989_999_999, "craft associated with a parent ship"),
                         (111_000_000, 111_999_999, "SAR aircraft (111MIDxxx)"),
                         (800_000_000, 899_999_999, "handheld VHF (8MIDxxxxx)")):
        if base <= hi and last >= lo:
            raise ValueError(f"MMSI block {base}..{last} overlaps {lo}..{hi}, reserved for "
                             f"{what}")


def mmsi_for(track_id: int, base: int = DEFAULT_MMSI_BASE,
             block: int = DEFAULT_MMSI_BLOCK) -> int:
    """The synthetic MMSI of a track: stable for its life (ids wrap after ``block``)."""
    return base + track_id % block


def ais_name(text: str) -> str:
    """``text`` in AIS's 6-bit characters, upper case, at most 20 (unknown ones dropped)."""
    name = "".join(ch for ch in clean_text(text) if ch in _SIXBIT and ch != "@")
    return name[:AIS_NAME_MAX].rstrip()


def _q(value: float, per_unit: int) -> float:
    """``value`` rounded to the field's unit (1/per_unit), nudged a quarter unit outwards:
    pyais truncates (``int(value * per_unit)``), which would lose up to a whole unit."""
    k = round(value * per_unit)
    return (k + math.copysign(0.25, k)) / per_unit if k else 0.0


def _sog_kn(target: Target) -> float:
    sog = target.speed_mps / KNOT if math.isfinite(target.speed_mps) else math.nan
    return _q(min(max(sog, 0.0), MAX_SOG_KN), 10) if math.isfinite(sog) else 102.3


def _cog_deg(target: Target) -> float:
    if not math.isfinite(target.course_rad):
        return 360.0  # not available
    cog = round(math.degrees(target.course_rad) % 360.0, 1)
    return 0.0 if cog >= 360.0 else _q(cog, 10)


def _second(t_ns: int) -> int:
    return int(t_ns // 1_000_000_000) % 60


def position_report(target: Target, mmsi: int, t_ns: int, msg_type: int = 18,
                    channel: str = "A") -> list[str]:
    """``!AIVDM`` sentence(s) of a type 18 or type 1 position report of ``target`` (already
    moved to ``t_ns``, the send instant)."""
    accuracy = int(target.sigma_pos_m <= ACCURATE_M)
    common: Fields = {"repeat": 0, "mmsi": mmsi, "speed": _sog_kn(target), "accuracy": accuracy,
              "lon": _q(float(target.lon_deg), 600_000), "lat": _q(float(target.lat_deg), 600_000),
              "course": _cog_deg(target), "heading": 511, "second": _second(t_ns),
              "raim": 0, "radio": 0}
    data: Fields
    if msg_type == 18:
        data = {"msg_type": 18, "reserved_1": 0, "reserved_2": 0, "cs": 1, "display": 0,
                "dsc": 0, "band": 1, "msg22": 0, "assigned": 0, **common}
    elif msg_type == 1:
        data = {"msg_type": 1, "status": 15, "turn": -128, "maneuver": 0, "spare_1": b"",
                **common}
    else:
        raise ValueError(f"AIS position report type {msg_type}: 1 or 18")
    return encode_dict(data, talker_id="AI", sentence_type="VDM", radio_channel=channel)


# ship and cargo type (ITU-R M.1371 table 53) of a track's class; 0: not available
SHIP_TYPES = {"sailing_boat": 36, "motor_boat": 37, "ship": 70}


def static_report(mmsi: int, name: str, channel: str = "A", class_name: str = "",
                  length_m: float = 0.0, width_m: float = 0.0) -> list[str]:
    """``!AIVDM`` of a type 24 part A (the name) and part B (ship type from the class,
    dimensions from the track's extent, reference point at its centre; no call sign) for
    ``mmsi``. Part B too: gpsd reports a type 24 only once it has both parts."""
    a: Fields = {"msg_type": 24, "repeat": 0, "mmsi": mmsi, "partno": 0,
         "shipname": ais_name(name), "spare_1": b""}
    half_l = min(max(int(round(length_m / 2)), 0), 511) if math.isfinite(length_m) else 0
    half_w = min(max(int(round(width_m / 2)), 0), 63) if math.isfinite(width_m) else 0
    b: Fields = {"msg_type": 24, "repeat": 0, "mmsi": mmsi, "partno": 1,
         "ship_type": SHIP_TYPES.get(class_name, 0), "vendorid": "", "model": 0, "serial": 0,
         "callsign": "", "to_bow": half_l, "to_stern": half_l, "to_port": half_w,
         "to_starboard": half_w, "spare_1": b""}
    return [*encode_dict(a, talker_id="AI", sentence_type="VDM", radio_channel=channel),
            *encode_dict(b, talker_id="AI", sentence_type="VDM", radio_channel=channel)]
