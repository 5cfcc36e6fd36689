"""WGS84 / ECEF / NED, mounts and attitude (vectorised)."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:
    from edge.messages import NavState


def rotation_zyx(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """R = Rz(yaw) @ Ry(pitch) @ Rx(roll), radians: child-frame vectors into the parent frame.

    With FRD frames, positive yaw turns the child's x axis to starboard, positive pitch
    raises its nose, positive roll lowers its starboard side.
    """
    cy, sy = math.cos(yaw), math.sin(yaw)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cr, sr = math.cos(roll), math.sin(roll)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


# WGS84 ellipsoid.
WGS84_A = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_B = WGS84_A * (1.0 - WGS84_F)
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)  # first eccentricity squared
WGS84_EP2 = WGS84_E2 / (1.0 - WGS84_E2)  # second eccentricity squared


def geodetic_to_ecef(lat_deg: npt.ArrayLike, lon_deg: npt.ArrayLike,
                     alt_m: npt.ArrayLike = 0.0) -> np.ndarray:
    """WGS84 geodetic (degrees, metres above the ellipsoid) -> ECEF, shape (..., 3)."""
    lat = np.radians(np.asarray(lat_deg, dtype=np.float64))
    lon = np.radians(np.asarray(lon_deg, dtype=np.float64))
    h = np.asarray(alt_m, dtype=np.float64)
    slat, clat = np.sin(lat), np.cos(lat)
    n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * slat * slat)
    x = (n + h) * clat * np.cos(lon)
    y = (n + h) * clat * np.sin(lon)
    z = (n * (1.0 - WGS84_E2) + h) * slat
    return np.stack(np.broadcast_arrays(x, y, z), axis=-1)


def ecef_to_geodetic(x: npt.ArrayLike, y: npt.ArrayLike,
                     z: npt.ArrayLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ECEF -> WGS84 (lat deg, lon deg, height m), by Bowring's iteration.

    Three iterations from Bowring's start reach well below a micrometre for any height
    between the Earth's centre region and far above it; the poles need no special case.
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    z = np.asarray(z, dtype=np.float64)
    p = np.hypot(x, y)
    lon = np.arctan2(y, x)
    beta = np.arctan2(z, (1.0 - WGS84_F) * p)
    lat = beta
    for _ in range(3):
        sb, cb = np.sin(beta), np.cos(beta)
        lat = np.arctan2(z + WGS84_EP2 * WGS84_B * sb ** 3, p - WGS84_E2 * WGS84_A * cb ** 3)
        beta = np.arctan2((1.0 - WGS84_F) * np.sin(lat), np.cos(lat))
    slat, clat = np.sin(lat), np.cos(lat)
    h = p * clat + z * slat - WGS84_A * np.sqrt(1.0 - WGS84_E2 * slat * slat)
    return np.degrees(lat), np.degrees(lon), h


def _ecef_to_ned_matrix(lat0_deg: float, lon0_deg: float) -> np.ndarray:
    """Rows are the N, E, D unit vectors at (lat0, lon0), in ECEF."""
    la, lo = math.radians(lat0_deg), math.radians(lon0_deg)
    sla, cla, slo, clo = math.sin(la), math.cos(la), math.sin(lo), math.cos(lo)
    return np.array([
        [-sla * clo, -sla * slo, cla],
        [-slo, clo, 0.0],
        [-cla * clo, -cla * slo, -sla],
    ])


def ecef_to_ned(ecef: npt.ArrayLike, lat0_deg: float, lon0_deg: float,
                alt0_m: float = 0.0) -> np.ndarray:
    """ECEF points (..., 3) -> NED (..., 3) about the origin (lat0, lon0, alt0)."""
    d = np.asarray(ecef, dtype=np.float64) - geodetic_to_ecef(lat0_deg, lon0_deg, alt0_m)
    out: np.ndarray = d @ _ecef_to_ned_matrix(lat0_deg, lon0_deg).T
    return out


def ned_to_ecef(ned: npt.ArrayLike, lat0_deg: float, lon0_deg: float,
                alt0_m: float = 0.0) -> np.ndarray:
    """NED (..., 3) about (lat0, lon0, alt0) -> ECEF (..., 3)."""
    n = np.asarray(ned, dtype=np.float64)
    out: np.ndarray = n @ _ecef_to_ned_matrix(lat0_deg, lon0_deg)
    out += geodetic_to_ecef(lat0_deg, lon0_deg, alt0_m)
    return out


def ned_to_geodetic(ned: npt.ArrayLike, lat0_deg: float, lon0_deg: float,
                    alt0_m: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """NED (N, 3) (or one (3,)) -> (lat deg, lon deg, alt m) arrays of shape (N,)."""
    e = ned_to_ecef(np.asarray(ned, dtype=np.float64).reshape(-1, 3), lat0_deg, lon0_deg,
                    alt0_m)
    return ecef_to_geodetic(e[:, 0], e[:, 1], e[:, 2])


def geodetic_to_ned(lat_deg: npt.ArrayLike, lon_deg: npt.ArrayLike, alt_m: npt.ArrayLike,
                    lat0_deg: float, lon0_deg: float, alt0_m: float = 0.0) -> np.ndarray:
    """Geodetic points -> NED (N, 3) about (lat0, lon0, alt0); scalars give shape (1, 3)."""
    ecef = geodetic_to_ecef(lat_deg, lon_deg, alt_m).reshape(-1, 3)
    return ecef_to_ned(ecef, lat0_deg, lon0_deg, alt0_m)


def body_to_ned(points_body: npt.ArrayLike, heading_rad: float, roll_rad: float = 0.0,
                pitch_rad: float = 0.0) -> np.ndarray:
    """Body FRD offsets (N, 3) -> NED offsets (N, 3) for the given attitude."""
    pts = np.asarray(points_body, dtype=np.float64).reshape(-1, 3)
    out: np.ndarray = pts @ rotation_zyx(heading_rad, pitch_rad, roll_rad).T
    return out


def body_to_geodetic(points_body: npt.ArrayLike,
                     nav: NavState) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Body FRD points (N, 3) (or one (3,)) -> (lat deg, lon deg, alt m) arrays of shape (N,).

    ``nav`` is the body origin's state. Its MSL altitude stands in for the ellipsoidal
    height: over a few km that changes horizontal positions by well under a centimetre.
    """
    ned = body_to_ned(points_body, nav.heading_rad, nav.roll_rad, nav.pitch_rad)
    return ned_to_geodetic(ned, nav.lat_deg, nav.lon_deg, nav.alt_m)


def range_bearing(lat0_deg: npt.ArrayLike, lon0_deg: npt.ArrayLike, lat_deg: npt.ArrayLike,
                  lon_deg: npt.ArrayLike) -> tuple[Any, Any]:
    """Horizontal range (m) and true bearing (rad, [0, 2pi)) from point 0 to the others.

    Taken from the local NED vector, which is what a chart plotter's ARPA display means
    over radar ranges. Scalars in give floats out; arrays broadcast.
    """
    la0, lo0, la, lo = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64)
                                             for v in (lat0_deg, lon0_deg, lat_deg, lon_deg)))
    shape = la.shape
    zero = np.zeros(shape)
    p = geodetic_to_ecef(la, lo, zero).reshape(-1, 3)
    p0 = geodetic_to_ecef(la0, lo0, zero).reshape(-1, 3)
    sla, cla = np.sin(np.radians(la0)).ravel(), np.cos(np.radians(la0)).ravel()
    slo, clo = np.sin(np.radians(lo0)).ravel(), np.cos(np.radians(lo0)).ravel()
    d = p - p0
    north = -sla * clo * d[:, 0] - sla * slo * d[:, 1] + cla * d[:, 2]
    east = -slo * d[:, 0] + clo * d[:, 1]
    rng = np.hypot(north, east).reshape(shape)
    brg = np.mod(np.arctan2(east, north), 2.0 * math.pi).reshape(shape)
    brg = np.where(brg >= 2.0 * math.pi, 0.0, brg)
    if rng.ndim == 0:
        return float(rng), float(brg)
    return rng, brg


def transform_points(xyz: npt.ArrayLike, R: npt.ArrayLike, t: npt.ArrayLike) -> np.ndarray:
    """``xyz @ R.T + t``: sensor-frame points (N, 3) into the parent frame, float32."""
    pts = np.asarray(xyz, dtype=np.float32).reshape(-1, 3)
    rot = np.asarray(R, dtype=np.float32)
    out: np.ndarray = pts @ rot.T + np.asarray(t, dtype=np.float32).reshape(1, 3)
    return out
