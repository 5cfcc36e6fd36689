"""NMEA 0183 encoders, checked with an independent parser (pynmea2, checksum required)."""

from __future__ import annotations

import datetime as dt
import math

import numpy as np
import pynmea2
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from edge import geo
from edge.messages import GnssFix, NavState, Target
from edge.outputs import nmea

NS = 1_000_000_000
T = int(dt.datetime(2025, 6, 1, 12, 34, 56, 780000, tzinfo=dt.timezone.utc).timestamp()) * NS
T += 780_000_000 - (T % NS)
OWN = NavState(t_ns=T, lat_deg=63.43677, lon_deg=10.39215, alt_m=2.1,
               heading_rad=math.radians(85.5), sog_mps=3.2 * nmea.KNOT,
               cog_rad=math.radians(87.0))


def make_target(ned: tuple[float, float], number: int = 7, track_id: int = 1234,
                class_name: str = "motor_boat", status: str = "T") -> Target:
    la, lo, _ = geo.ned_to_geodetic(np.array([ned[0], ned[1], 0.0]), OWN.lat_deg, OWN.lon_deg,
                                    0.0)
    rng, brg = geo.range_bearing(OWN.lat_deg, OWN.lon_deg, float(la[0]), float(lo[0]))
    return Target(track_id=track_id, number=number, t_ns=T, lat_deg=float(la[0]),
                  lon_deg=float(lo[0]), range_m=rng, bearing_rad=brg,
                  course_rad=math.radians(270.0), speed_mps=4.1 * nmea.KNOT,
                  class_name=class_name, status=status, n_points=40)


def parse(s: str) -> pynmea2.NMEASentence:
    assert len(s) + 2 <= 82
    assert s.isascii()
    return pynmea2.parse(s, check=True)


def test_checksum_and_sentence_match_known_examples() -> None:
    # Sentences from the research note's crafted epoch (checksums verified by gpsd/Signal K).
    assert nmea.sentence("HCHDT,85.5,T") == "$HCHDT,85.5,T*11"
    assert nmea.sentence("GPZDA,120000.00,01,06,2025,00,00") == \
        "$GPZDA,120000.00,01,06,2025,00,00*67"
    assert nmea.checksum("RAOSD,85.5,A,87.0,P,3.2,P,,,N") == "40"
    with pytest.raises(ValueError, match="82"):
        nmea.sentence("GPTXT," + "X" * 80)


def test_format_lat_lon() -> None:
    assert nmea.format_lat(63.43677) == ("6326.20620", "N")
    assert nmea.format_lat(-45.8775671667) == ("4552.65403", "S")
    assert nmea.format_lon(10.39215) == ("01023.52900", "E")
    assert nmea.format_lon(-71.031) == ("07101.86000", "W")
    # Minutes that round up to 60 carry into the degrees.
    assert nmea.format_lat(10.9999999999) == ("1100.00000", "N")
    assert nmea.format_lat(1.5, decimals=4) == ("0130.0000", "N")


@settings(max_examples=300, deadline=None)
@given(st.floats(-89.9999, 89.9999), st.floats(-179.9999, 179.9999))
def test_lat_lon_round_trip_through_pynmea2(lat: float, lon: float) -> None:
    nav = NavState(t_ns=T, lat_deg=lat, lon_deg=lon, alt_m=0.0, heading_rad=0.0)
    msg = parse(nmea.gga(nav, T))
    # 5 decimals of minutes: half a unit is 5e-6 minutes.
    assert abs(msg.latitude - lat) * 60 <= 5.0001e-6
    assert abs(msg.longitude - lon) * 60 <= 5.0001e-6


def test_ttm_fields() -> None:
    tgt = make_target((370.0, 370.0))
    s = nmea.ttm(tgt, T)
    assert s.startswith("$RATTM,07,")
    msg = parse(s)
    assert isinstance(msg, pynmea2.types.talker.TTM)
    assert len(msg.data) == 15
    assert msg.target_number == 7
    assert float(msg.distance) == pytest.approx(370.0 * math.sqrt(2) / 1852, abs=5e-4)
    assert float(msg.bearing) == pytest.approx(45.0, abs=0.01)
    assert msg.brg_ref == "T"
    assert float(msg.speed) == pytest.approx(4.1, abs=0.05)
    assert float(msg.cog) == pytest.approx(270.0, abs=0.05)
    assert msg.cog_unit == "T"
    assert msg.dist_unit == "N"
    assert msg.name == "MOTORBOAT1234"
    assert msg.status == "T"
    assert msg.reference == ""
    assert msg.timestamp == dt.time(12, 34, 56, 780000, tzinfo=dt.timezone.utc)
    assert msg.acquisition == "A"


def test_tll_fields_and_consistency_with_ttm() -> None:
    tgt = make_target((-1200.0, 2500.0), number=42, status="Q")
    t_msg = parse(nmea.ttm(tgt, T))
    l_msg = parse(nmea.tll(tgt, T))
    assert isinstance(l_msg, pynmea2.types.talker.TLL)
    assert l_msg.target_number == 42 == t_msg.target_number
    assert l_msg.target_name == t_msg.name
    assert l_msg.target_status == "Q" == t_msg.status
    assert l_msg.timestamp == t_msg.timestamp
    lat = pynmea2.dm_to_sd(l_msg.lat) * (-1 if l_msg.lat_dir == "S" else 1)
    lon = pynmea2.dm_to_sd(l_msg.lon) * (-1 if l_msg.lon_dir == "W" else 1)
    assert lat == pytest.approx(tgt.lat_deg, abs=1e-6)
    assert lon == pytest.approx(tgt.lon_deg, abs=1e-6)
    # The TTM range/bearing from own ship's GGA lands on the TLL position.
    own = parse(nmea.gga(OWN, T))
    rng, brg = geo.range_bearing(own.latitude, own.longitude, lat, lon)
    assert float(t_msg.distance) * 1852 == pytest.approx(rng, abs=1.0)
    assert float(t_msg.bearing) == pytest.approx(math.degrees(brg), abs=0.01)


def test_names_are_shortened_to_fit() -> None:
    tgt = make_target((-80000.0, -150000.0), number=99, track_id=987654321,
                      class_name="very long class name indeed")
    tgt = Target(**{**tgt.__dict__, "speed_mps": 123.4 * nmea.KNOT})
    for s in (nmea.ttm(tgt, T), nmea.tll(tgt, T)):
        msg = parse(s)
        name = msg.name if hasattr(msg, "acquisition") else msg.target_name
        assert len(name) <= 20
        assert name.endswith("987654321")
    assert len(nmea.ttm(tgt, T)) + 2 == 82  # this one had to be shortened


def test_lost_status_and_number_wrap() -> None:
    tgt = make_target((10.0, 0.0), number=123, status="L")
    msg = parse(nmea.ttm(tgt, T))
    assert msg.status == "L"
    assert msg.data[0] == "23"


def test_own_ship_sentences() -> None:
    g = parse(nmea.gga(OWN, T))
    assert g.sentence_type == "GGA"
    assert g.talker == "GP"
    assert g.gps_qual == 1
    assert g.latitude == pytest.approx(OWN.lat_deg, abs=1e-7)
    assert g.longitude == pytest.approx(OWN.lon_deg, abs=1e-7)
    assert g.altitude == pytest.approx(2.1)
    assert g.timestamp == dt.time(12, 34, 56, 780000, tzinfo=dt.timezone.utc)

    r = parse(nmea.rmc(OWN, T))
    assert r.status == "A"
    assert r.datestamp == dt.date(2025, 6, 1)
    assert r.spd_over_grnd == pytest.approx(3.2, abs=0.01)
    assert r.true_course == pytest.approx(87.0, abs=0.05)
    assert r.latitude == pytest.approx(OWN.lat_deg, abs=1e-7)

    h = parse(nmea.hdt(OWN))
    assert h.talker == "HC"
    assert float(h.heading) == pytest.approx(85.5)
    assert h.hdg_true == "T"

    o = parse(nmea.osd(OWN))
    assert isinstance(o, pynmea2.types.talker.OSD)
    assert float(o.heading) == pytest.approx(85.5)
    assert o.status == "A"
    assert float(o.course) == pytest.approx(87.0)
    assert float(o.speed) == pytest.approx(3.2)
    assert o.speed_unit == "N"


def test_invalid_nav_says_so() -> None:
    bad = NavState(**{**OWN.__dict__, "valid": False})
    assert parse(nmea.gga(bad, T)).gps_qual == 0
    assert parse(nmea.rmc(bad, T)).status == "V"


def test_gga_relays_the_receivers_fix() -> None:
    # An RTK fixed epoch: the receiver's quality, satellites, HDOP, geoid separation and
    # differential age/station go out as it gave them; the position stays the body origin's.
    fix = GnssFix("gnss", T - 50_000_000, 63.437, 10.392, 3.5, quality=4, num_sats=8, hdop=0.72,
                  geoid_sep_m=39.85, diff_age_s=6.6, diff_station="0133")
    nav = NavState(**{**OWN.__dict__, "fix": fix})
    s = nmea.gga(nav, T)
    g = parse(s)
    assert g.gps_qual == 4
    assert g.data[6] == "08"  # two digits, as receivers write it
    assert g.num_sats == "08"
    assert float(g.horizontal_dil) == 0.72
    assert g.geo_sep == "39.85"
    assert g.geo_sep_units == "M"
    assert float(g.age_gps_data) == 6.6
    assert g.ref_station_id == "0133"
    assert g.latitude == pytest.approx(OWN.lat_deg, abs=1e-7)
    assert g.longitude == pytest.approx(OWN.lon_deg, abs=1e-7)
    assert g.altitude == pytest.approx(OWN.alt_m)
    assert g.timestamp == dt.time(12, 34, 56, 780000, tzinfo=dt.timezone.utc)
    # Float RTK without differential fields: those stay empty.
    bare = GnssFix("gnss", T, 63.437, 10.392, quality=5, num_sats=17, hdop=1.0)
    g = parse(nmea.gga(NavState(**{**OWN.__dict__, "fix": bare}), T))
    assert (g.gps_qual, g.num_sats, g.horizontal_dil) == (5, "17", "1.0")
    assert (g.geo_sep, g.age_gps_data, g.ref_station_id) == ("", "", "")


def test_gga_of_a_stale_fix_says_no_fix() -> None:
    fix = GnssFix("gnss", T, 63.437, 10.392, quality=4, num_sats=8, hdop=0.72,
                  geoid_sep_m=40.5, diff_age_s=1.0, diff_station="0001")
    g = parse(nmea.gga(NavState(**{**OWN.__dict__, "fix": fix, "valid": False}), T))
    assert g.gps_qual == 0
    assert (g.num_sats, g.horizontal_dil, g.geo_sep, g.age_gps_data, g.ref_station_id) == \
        ("", "", "", "", "")


def test_gga_that_would_be_too_long_drops_precision_not_the_fix() -> None:
    fix = GnssFix("gnss", T, -45.5, -170.5, quality=4, num_sats=12, hdop=12.34,
                  geoid_sep_m=-107.125, diff_age_s=999.5, diff_station="1023")
    nav = NavState(**{**OWN.__dict__, "lat_deg": -45.5, "lon_deg": -170.5, "alt_m": -1234.56,
                      "fix": fix})
    s = nmea.gga(nav, T)
    g = parse(s)
    assert (g.gps_qual, g.num_sats, float(g.horizontal_dil)) == (4, "12", pytest.approx(12.3))
    assert g.latitude == pytest.approx(-45.5, abs=2e-6)
    assert g.altitude == pytest.approx(-1234.6)


def test_directions_wrap_at_360() -> None:
    nav = NavState(**{**OWN.__dict__, "heading_rad": math.radians(359.99)})
    assert nmea.hdt(nav).startswith("$HCHDT,0.0,T*")
    nav = NavState(**{**OWN.__dict__, "heading_rad": -math.pi / 2})
    assert nmea.hdt(nav).startswith("$HCHDT,270.0,T*")
