"""NavHistory on hand-made histories with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from edge import geo
from edge.messages import Attitude, GnssFix, NavState, Velocity
from edge.navstate import NavHistory

NS = 1_000_000_000
LAT0, LON0 = 63.43677, 10.39215
T0 = 1_750_000_000 * NS


def fix_at(ned: tuple[float, float, float], t_ns: int) -> GnssFix:
    la, lo, h = geo.ned_to_geodetic(np.array(ned), LAT0, LON0, 0.0)
    return GnssFix("gnss", t_ns, float(la[0]), float(lo[0]), float(h[0]))


def ned_of(nav: NavState) -> np.ndarray:
    return geo.geodetic_to_ned(nav.lat_deg, nav.lon_deg, nav.alt_m, LAT0, LON0, 0.0)[0]


def test_empty_history_gives_none() -> None:
    h = NavHistory()
    assert h.at(T0) is None
    assert h.latest() is None
    h.push(Velocity("gnss", T0, 1.0, 0.0))
    h.push(Attitude("gnss", T0, 0.5))
    assert h.at(T0) is None


def test_position_interpolates_linearly() -> None:
    h = NavHistory()
    h.push(fix_at((0.0, 0.0, 0.0), T0))
    h.push(fix_at((10.0, -4.0, 0.0), T0 + NS))
    nav = h.at(T0 + NS // 4)
    assert nav is not None
    assert nav.valid
    np.testing.assert_allclose(ned_of(nav), [2.5, -1.0, 0.0], atol=1e-6)
    assert nav.t_ns == T0 + NS // 4
    # No velocity source: SOG/COG come from the fixes; no attitude: heading is the COG.
    assert nav.sog_mps == pytest.approx(math.hypot(10, 4), rel=1e-6)
    assert nav.cog_rad == pytest.approx(math.atan2(-4, 10) % (2 * math.pi), abs=1e-6)
    assert nav.heading_rad == pytest.approx(nav.cog_rad)


def test_extrapolation_with_sog_cog_then_invalid() -> None:
    h = NavHistory(max_extrapolation_s=1.0)
    h.push(fix_at((0.0, 0.0, 0.0), T0))
    h.push(Velocity("gnss", T0, 2.0, math.pi / 2))  # 2 m/s due east
    nav = h.at(T0 + NS // 2)
    assert nav is not None
    assert nav.valid
    np.testing.assert_allclose(ned_of(nav), [0.0, 1.0, 0.0], atol=1e-6)
    late = h.at(T0 + 3 * NS)
    assert late is not None
    assert not late.valid
    # Extrapolated no further than the limit.
    np.testing.assert_allclose(ned_of(late), [0.0, 2.0, 0.0], atol=1e-6)
    early = h.at(T0 - 5 * NS)
    assert early is not None
    assert not early.valid


def test_an_outage_between_fixes_is_not_valid() -> None:
    h = NavHistory(max_extrapolation_s=1.0)
    h.push(fix_at((0.0, 0.0, 0.0), T0))
    h.push(fix_at((100.0, 0.0, 0.0), T0 + 10 * NS))
    mid = h.at(T0 + 5 * NS)
    assert mid is not None
    assert not mid.valid
    np.testing.assert_allclose(ned_of(mid), [50.0, 0.0, 0.0], atol=1e-6)
    near = h.at(T0 + 9 * NS + NS // 2)
    assert near is not None
    assert near.valid


def test_heading_interpolates_on_the_circle() -> None:
    h = NavHistory()
    h.push(fix_at((0.0, 0.0, 0.0), T0))
    h.push(Attitude("gnss", T0, math.radians(359.0), roll_rad=0.1, pitch_rad=-0.02))
    h.push(Attitude("gnss", T0 + NS, math.radians(3.0), roll_rad=0.3, pitch_rad=0.02))
    nav = h.at(T0 + NS // 4)
    assert nav is not None
    assert math.degrees(nav.heading_rad) == pytest.approx(0.0, abs=1e-9) or \
        math.degrees(nav.heading_rad) == pytest.approx(360.0, abs=1e-9)
    assert nav.roll_rad == pytest.approx(0.15)
    assert nav.pitch_rad == pytest.approx(-0.01)


def test_cog_interpolates_on_the_circle() -> None:
    h = NavHistory()
    h.push(fix_at((0.0, 0.0, 0.0), T0))
    h.push(Velocity("gnss", T0, 1.0, math.radians(350.0)))
    h.push(Velocity("gnss", T0 + NS, 3.0, math.radians(10.0)))
    nav = h.at(T0 + NS // 2)
    assert nav is not None
    assert nav.sog_mps == pytest.approx(2.0)
    assert math.degrees(nav.cog_rad) % 360 == pytest.approx(0.0, abs=1e-9) or \
        math.degrees(nav.cog_rad) == pytest.approx(360.0, abs=1e-9)


def test_lever_arm_is_removed() -> None:
    # Antenna 2 m forward and 1 m up; the ship heads east: origin 2 m west of the antenna.
    h = NavHistory(antenna_body=np.array([2.0, 0.0, -1.0]))
    h.push(fix_at((0.0, 0.0, 0.0), T0))
    h.push(Attitude("gnss", T0, math.pi / 2))
    nav = h.at(T0)
    assert nav is not None
    np.testing.assert_allclose(ned_of(nav), [0.0, -2.0, 1.0], atol=1e-6)
    # Rolled 90 deg to starboard: an antenna 3 m up the mast is 3 m to starboard (south).
    h2 = NavHistory(antenna_body=np.array([0.0, 0.0, -3.0]))
    h2.push(fix_at((0.0, 0.0, 0.0), T0))
    h2.push(Attitude("gnss", T0, math.pi / 2, roll_rad=math.pi / 2, pitch_rad=0.0))
    nav2 = h2.at(T0)
    assert nav2 is not None
    np.testing.assert_allclose(ned_of(nav2), [3.0, 0.0, 0.0], atol=1e-6)


def test_out_of_order_and_duplicates() -> None:
    fixes = [fix_at((float(k), 0.0, 0.0), T0 + k * NS) for k in range(6)]
    ordered = NavHistory()
    for f in fixes:
        ordered.push(f)
    shuffled = NavHistory()
    for k in (3, 0, 5, 1, 4, 2, 2, 0):
        shuffled.push(fixes[k])
    for t in (T0, T0 + 1_500_000_000, T0 + 4 * NS + 1, T0 + 5 * NS):
        a, b = ordered.at(t), shuffled.at(t)
        assert a is not None
        assert b is not None
        np.testing.assert_allclose(ned_of(a), ned_of(b), atol=1e-9)
    # A duplicate time replaces the earlier sample.
    shuffled.push(fix_at((100.0, 0.0, 0.0), T0 + 5 * NS))
    last = shuffled.latest()
    assert last is not None
    assert last.t_ns == T0 + 5 * NS
    np.testing.assert_allclose(ned_of(last), [100.0, 0.0, 0.0], atol=1e-6)


def test_horizon_bounds_memory_and_keeps_answers() -> None:
    h = NavHistory(horizon_s=5.0)
    for k in range(2000):  # 200 s at 10 Hz, moving north at 1 m/s
        h.push(fix_at((0.1 * k, 0.0, 0.0), T0 + k * NS // 10))
    assert h._fix.n < 300  # bounded: old samples beyond the horizon are dropped
    nav = h.at(T0 + 1995 * NS // 10 + NS // 20)
    assert nav is not None
    np.testing.assert_allclose(ned_of(nav), [199.55, 0.0, 0.0], atol=1e-6)
    old = h.at(T0)
    assert old is not None
    assert not old.valid


def test_rejects_non_finite_and_other_messages() -> None:
    h = NavHistory()
    assert not h.push(GnssFix("gnss", T0, float("nan"), 0.0))
    assert not h.push(Attitude("gnss", T0, float("inf")))
    assert not h.push("not a message")  # type: ignore[arg-type]
    assert h.latest() is None


def test_the_nearest_fix_rides_along_unchanged() -> None:
    h = NavHistory(horizon_s=5.0)
    fixes = [GnssFix("gnss", T0 + k * NS // 10, LAT0, LON0 + 1e-6 * k, quality=4 if k % 3 else 5,
                     num_sats=k % 40, hdop=0.5 + k / 1000, diff_station=f"{k % 1024:04d}")
             for k in range(600)]  # past the first capacity and the horizon: shifts and trims
    for k in (*range(585), 590, 586, 588, 585, 587, 589, *range(591, 600)):  # some out of order
        h.push(fixes[k])
    for k in range(560, 600):
        nav = h.at(fixes[k].t_ns)
        assert nav is not None
        assert nav.fix is fixes[k]
    for k in (561, 587):  # 30 ms after a fix: that fix; 70 ms after: the next one
        after = h.at(fixes[k].t_ns + 30_000_000)
        before = h.at(fixes[k].t_ns + 70_000_000)
        assert after is not None
        assert before is not None
        assert after.fix is fixes[k]
        assert before.fix is fixes[k + 1]
    newest = h.at(fixes[-1].t_ns + NS // 2)  # extrapolated: still the newest fix
    assert newest is not None
    assert newest.fix is fixes[-1]
    h.push(GnssFix("gnss", fixes[-1].t_ns, LAT0, LON0, quality=2))  # same time: newer wins
    last = h.latest()
    assert last is not None
    assert last.fix is not None
    assert last.fix.quality == 2
