"""The relayed own-ship GGA repeats the receiver's fix: real receiver logs (an RTK rover and a
u-blox ZED-F9P, gpsd corpus) through the real driver, the nav history and the encoder, read
back with pynmea2 and compared with each GGA the receiver wrote.
"""

from __future__ import annotations

import datetime as dt

import numpy as np
import pynmea2
import pytest

from drivers.nmea_gnss import NmeaStreamParser
from edge import geo
from edge.messages import GnssFix
from edge.navstate import NavHistory
from edge.outputs import nmea
from tests.conftest import RECORDINGS

NS = 1_000_000_000
ANTENNA = (-1.0, 0.5, -3.2)  # FRD: aft, to starboard and above the body origin


def host_ns(y: int, mo: int, d: int) -> int:
    return int(dt.datetime(y, mo, d, 12, tzinfo=dt.timezone.utc).timestamp()) * NS


@pytest.mark.parametrize(("log", "host", "qualities"), [
    ("nmea-rtk.log", host_ns(2020, 3, 18), {2, 4}),  # DGPS, then RTK fixed
    ("ublox-zed-f9p-nmea.log", host_ns(2019, 4, 12), {1}),
])
def test_relayed_gga_carries_the_receivers_fix(log: str, host: int, qualities: set[int]) -> None:
    lines = (RECORDINGS / "nmea" / "gnss" / log).read_bytes().splitlines()
    parser = NmeaStreamParser("gnss")
    hist = NavHistory(ANTENNA)
    relayed = 0
    seen: set[int] = set()
    for k, line in enumerate(lines):
        if line.startswith(b"#"):
            continue
        out = parser.feed(line + b"\r\n", host + k * NS // 100)
        for msg in out:
            hist.push(msg)
        fixes = [m for m in out if isinstance(m, GnssFix)]
        if b"GGA," not in line or not fixes:
            continue
        raw = pynmea2.parse(line.decode("ascii"), check=True)
        (fix,) = fixes
        send = fix.t_ns + 50_000_000  # the sink sends a little after the fix
        nav = hist.at(send)
        assert nav is not None
        assert nav.valid
        sent = nmea.gga(nav, send)
        assert len(sent) + 2 <= 82
        g = pynmea2.parse(sent, check=True)
        assert g.gps_qual == raw.gps_qual
        assert g.num_sats == raw.num_sats  # same digits: "09", not "9"
        assert float(g.horizontal_dil) == float(raw.horizontal_dil)
        if raw.geo_sep:
            assert float(g.geo_sep) == pytest.approx(float(raw.geo_sep), abs=0.05)
        else:
            assert g.geo_sep == ""
        assert g.age_gps_data == raw.age_gps_data
        assert g.ref_station_id == raw.ref_station_id
        # The time is the send instant and the position the body origin's, not the antenna's.
        secs, rest = divmod(send, NS)
        when = dt.datetime.fromtimestamp(secs, dt.timezone.utc) + dt.timedelta(
            microseconds=rest // 10_000_000 * 10_000)
        assert g.timestamp == when.timetz()
        lever = geo.body_to_ned(np.array(ANTENNA), nav.heading_rad, nav.roll_rad,
                                nav.pitch_rad)[0]
        ned = geo.geodetic_to_ned(g.latitude, g.longitude, 0.0, raw.latitude, raw.longitude,
                                  0.0)[0]
        drift = geo.geodetic_to_ned(nav.lat_deg, nav.lon_deg, 0.0, raw.latitude,
                                    raw.longitude, 0.0)[0]
        assert np.hypot(*(ned[:2] - drift[:2])) < 0.25  # the encoding's rounding only
        assert np.hypot(*(drift[:2] + lever[:2])) < 0.5  # lever arm off (+ 50 ms of motion)
        seen.add(raw.gps_qual)
        relayed += 1
    assert relayed >= 15
    assert seen == qualities
