"""WGS84 / ECEF / NED conversions against pymap3d, and the body frame by hand."""

from __future__ import annotations

import math

import numpy as np
import pymap3d
import pytest

from edge import geo
from edge.messages import NavState

RNG = np.random.default_rng(20240611)
N = 200


def _random_origin_and_points() -> tuple[np.ndarray, ...]:
    lat0 = RNG.uniform(-80, 80, N)
    lon0 = RNG.uniform(-180, 180, N)
    alt0 = RNG.uniform(-50, 500, N)
    ned = RNG.uniform(-5000, 5000, (N, 3))
    ned[:, 2] = RNG.uniform(-100, 100, N)
    return lat0, lon0, alt0, ned


def test_geodetic_to_ecef_matches_pymap3d() -> None:
    lat = RNG.uniform(-90, 90, N)
    lon = RNG.uniform(-180, 180, N)
    alt = RNG.uniform(-100, 10000, N)
    ours = geo.geodetic_to_ecef(lat, lon, alt)
    ref = np.stack(pymap3d.geodetic2ecef(lat, lon, alt), axis=-1)
    np.testing.assert_allclose(ours, ref, atol=1e-3, rtol=0)


def test_ecef_to_geodetic_matches_pymap3d_and_round_trips() -> None:
    lat = RNG.uniform(-90, 90, N)
    lon = RNG.uniform(-180, 180, N)
    alt = RNG.uniform(-100, 20000, N)
    x, y, z = pymap3d.geodetic2ecef(lat, lon, alt)
    la, lo, h = geo.ecef_to_geodetic(x, y, z)
    rla, rlo, rh = pymap3d.ecef2geodetic(x, y, z)
    # 1e-8 deg is about a millimetre on the ground.
    np.testing.assert_allclose(la, rla, atol=1e-8, rtol=0)
    np.testing.assert_allclose(lo, rlo, atol=1e-8, rtol=0)
    np.testing.assert_allclose(h, rh, atol=1e-3, rtol=0)
    back = geo.geodetic_to_ecef(la, lo, h)
    np.testing.assert_allclose(back, np.stack([x, y, z], axis=-1), atol=1e-6, rtol=0)


def test_ecef_to_geodetic_at_the_poles() -> None:
    la, lo, h = geo.ecef_to_geodetic([0.0, 0.0], [0.0, 0.0], [geo.WGS84_B + 10, -geo.WGS84_B])
    np.testing.assert_allclose(la, [90.0, -90.0])
    np.testing.assert_allclose(h, [10.0, 0.0], atol=1e-6)


def test_ned_round_trip_matches_pymap3d() -> None:
    lat0, lon0, alt0, ned = _random_origin_and_points()
    for i in range(N):
        la, lo, h = geo.ned_to_geodetic(ned[i], lat0[i], lon0[i], alt0[i])
        rla, rlo, rh = pymap3d.ned2geodetic(*ned[i], lat0[i], lon0[i], alt0[i])
        # Compare on the ground: the difference between both answers, in metres.
        diff = geo.geodetic_to_ned(la, lo, h, rla, rlo, rh)
        assert np.abs(diff).max() < 1e-3
        back = geo.geodetic_to_ned(la, lo, h, lat0[i], lon0[i], alt0[i])
        np.testing.assert_allclose(back[0], ned[i], atol=1e-3)
        ref = pymap3d.geodetic2ned(rla, rlo, rh, lat0[i], lon0[i], alt0[i])
        np.testing.assert_allclose(back[0], ref, atol=1e-3)


def test_vectorised_ned_shapes() -> None:
    ned = RNG.uniform(-100, 100, (7, 3))
    la, lo, h = geo.ned_to_geodetic(ned, 63.4, 10.4, 5.0)
    assert la.shape == lo.shape == h.shape == (7,)
    back = geo.geodetic_to_ned(la, lo, h, 63.4, 10.4, 5.0)
    assert back.shape == (7, 3)
    np.testing.assert_allclose(back, ned, atol=1e-6)
    ecef = geo.ned_to_ecef(ned, 63.4, 10.4, 5.0)
    np.testing.assert_allclose(geo.ecef_to_ned(ecef, 63.4, 10.4, 5.0), ned, atol=1e-6)


def test_body_to_ned_by_hand() -> None:
    axes = np.eye(3)
    # Heading 90 deg: bow points east, starboard points south, down stays down.
    out = geo.body_to_ned(axes, math.radians(90.0))
    np.testing.assert_allclose(out, [[0, 1, 0], [-1, 0, 0], [0, 0, 1]], atol=1e-12)
    # Heading 0, pitch +30 deg (nose up): the bow vector rises (D negative).
    out = geo.body_to_ned([[1.0, 0, 0]], 0.0, pitch_rad=math.radians(30.0))
    np.testing.assert_allclose(out[0], [math.cos(math.radians(30)), 0, -0.5], atol=1e-12)
    # Heading 0, roll +90 deg (starboard down): the starboard vector points down.
    out = geo.body_to_ned([[0, 1.0, 0]], 0.0, roll_rad=math.radians(90.0))
    np.testing.assert_allclose(out[0], [0, 0, 1], atol=1e-12)


def test_body_to_geodetic_heading_east() -> None:
    nav = NavState(t_ns=0, lat_deg=10.0, lon_deg=20.0, alt_m=0.0, heading_rad=math.pi / 2)
    la, lo, h = geo.body_to_geodetic(np.array([[100.0, 0.0, 0.0], [0.0, 50.0, -2.0]]), nav)
    ned = geo.geodetic_to_ned(la, lo, h, 10.0, 20.0, 0.0)
    np.testing.assert_allclose(ned, [[0, 100, 0], [-50, 0, -2]], atol=1e-6)
    assert h[1] == pytest.approx(2.0, abs=1e-3)
    la1, lo1, _ = geo.body_to_geodetic(np.array([100.0, 0.0, 0.0]), nav)
    assert la1.shape == (1,)
    assert lo1[0] > 20.0


def test_range_bearing() -> None:
    lat0, lon0 = 63.43677, 10.39215
    ned = np.array([[1000.0, 0, 0], [0, 1000.0, 0], [-1000.0, 0, 0], [0, -1000.0, 0],
                    [3000.0, -3000.0, 0]])
    la, lo, _ = geo.ned_to_geodetic(ned, lat0, lon0, 0.0)
    rng, brg = geo.range_bearing(lat0, lon0, la, lo)
    np.testing.assert_allclose(rng, [1000, 1000, 1000, 1000, 3000 * math.sqrt(2)], atol=0.01)
    np.testing.assert_allclose(np.degrees(brg), [0, 90, 180, 270, 315], atol=1e-4)
    assert np.all((brg >= 0) & (brg < 2 * math.pi))
    r1, b1 = geo.range_bearing(lat0, lon0, la[1], lo[1])
    assert isinstance(r1, float)
    assert isinstance(b1, float)
    assert r1 == pytest.approx(1000.0, abs=0.01)
    # Against pymap3d's own NED of the same point.
    n, e, _ = pymap3d.geodetic2ned(la[4], lo[4], 0.0, lat0, lon0, 0.0)
    assert rng[4] == pytest.approx(math.hypot(n, e), abs=1e-3)


def test_range_bearing_across_the_antimeridian() -> None:
    rng, brg = geo.range_bearing(0.0, 179.999, 0.0, -179.999)
    assert rng == pytest.approx(222.6, abs=0.5)
    assert math.degrees(brg) == pytest.approx(90.0, abs=1e-3)


def test_transform_points() -> None:
    pts = np.array([[1.0, 0.0, 0.0], [0.0, 2.0, 0.0]], dtype=np.float32)
    R = geo.rotation_zyx(math.radians(90.0), 0.0, 0.0)
    out = geo.transform_points(pts, R, np.array([10.0, 0.0, -1.0]))
    assert out.dtype == np.float32
    assert out.shape == (2, 3)
    np.testing.assert_allclose(out, [[10, 1, -1], [8, 0, -1]], atol=1e-6)
