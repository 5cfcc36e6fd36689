"""The tangent plane at an anchor: WGS84 <-> (north, east) metres, exact (through ECEF).

The tracker keeps its tracks in such a plane around the own ship. The anchor's ECEF position
and rotation are computed once; the conversions are ``edge.geo``'s arithmetic at height 0,
bit for bit (the tests check), in a third of its numpy calls: they run every scan for every
track and detection.
"""

from __future__ import annotations

import math

import numpy as np

from edge.geo import WGS84_A, WGS84_B, WGS84_E2, WGS84_EP2, WGS84_F, geodetic_to_ecef

_BOWRING_ITERATIONS = 3  # edge.geo.ecef_to_geodetic's


class TangentPlane:
    """The tangent plane at an anchor: WGS84 <-> (north, east) metres, exact (through
    ECEF), with the anchor's ECEF position and rotation computed once."""

    def __init__(self, lat_deg: float, lon_deg: float) -> None:
        self.lat, self.lon = lat_deg, lon_deg
        la, lo = math.radians(lat_deg), math.radians(lon_deg)
        sla, cla, slo, clo = math.sin(la), math.cos(la), math.sin(lo), math.cos(lo)
        self.rot = np.array([[-sla * clo, -sla * slo, cla], [-slo, clo, 0.0]])  # N, E rows
        self.ecef0 = geodetic_to_ecef(lat_deg, lon_deg, 0.0).reshape(3)

    def to_plane(self, lat: np.ndarray, lon: np.ndarray) -> np.ndarray:
        """``geodetic_to_ecef``'s arithmetic at height 0, bit for bit (the test suite
        checks), in a third of its numpy calls."""
        la, lo = np.radians(lat), np.radians(lon)
        slat = np.sin(la)
        n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * slat * slat)
        nc = n * np.cos(la)
        e = np.empty((len(la), 3))
        np.multiply(nc, np.cos(lo), out=e[:, 0])
        np.multiply(nc, np.sin(lo), out=e[:, 1])
        np.multiply(n * (1.0 - WGS84_E2), slat, out=e[:, 2])
        e -= self.ecef0
        out: np.ndarray = e @ self.rot.T
        return out

    def point(self, lat_deg: float, lon_deg: float) -> np.ndarray:
        """One point, without numpy's per-call overhead."""
        la, lo = math.radians(lat_deg), math.radians(lon_deg)
        sla = math.sin(la)
        n = WGS84_A / math.sqrt(1.0 - WGS84_E2 * sla * sla)
        e = (n * math.cos(la) * math.cos(lo) - self.ecef0[0],
             n * math.cos(la) * math.sin(lo) - self.ecef0[1],
             n * (1.0 - WGS84_E2) * sla - self.ecef0[2])
        r = self.rot
        return np.array([r[0, 0] * e[0] + r[0, 1] * e[1] + r[0, 2] * e[2],
                         r[1, 0] * e[0] + r[1, 1] * e[1]])

    def to_geodetic(self, ne: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``ecef_to_geodetic``'s Bowring iterations, bit for bit (the test suite checks),
        without the height and the last iteration's unused reduced latitude."""
        ecef = ne @ self.rot + self.ecef0
        x, y, z = ecef[:, 0], ecef[:, 1], ecef[:, 2]
        p = np.hypot(x, y)
        lon = np.arctan2(y, x)
        beta = np.arctan2(z, (1.0 - WGS84_F) * p)
        for k in range(_BOWRING_ITERATIONS):
            sb, cb = np.sin(beta), np.cos(beta)
            lat = np.arctan2(z + WGS84_EP2 * WGS84_B * sb ** 3, p - WGS84_E2 * WGS84_A * cb ** 3)
            if k + 1 < _BOWRING_ITERATIONS:
                beta = np.arctan2((1.0 - WGS84_F) * np.sin(lat), np.cos(lat))
        return np.degrees(lat), np.degrees(lon)
