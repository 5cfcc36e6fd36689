"""A target moved to another instant, and its closest point of approach (CPA/TCPA).

Every sink describes the world at the instant it sends (DESIGN, "Outputs"): the report's
targets are at the tick's time, the own ship at the nav state's. :func:`at` moves both to
the send instant on their velocities over ground (the tracker's constant-velocity model,
the nav state's SOG/COG), recomputes range and bearing from where the own ship is then, and
CPA/TCPA from the two velocities. The position covariance grows with the velocity's over
the gap (``P + dt^2 V``, the prediction without process noise: a lower bound, honest for the
fraction of a second a sink extrapolates).

:func:`move` does it for a whole report at once, as arrays (what the MAVLink encoder
rasterises), :func:`at_many` gives the moved targets, and :func:`at` is its one-target form.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from edge.geo import WGS84_A, WGS84_E2, ned_to_geodetic, range_bearing
from edge.messages import NavState, Target

_NS = 1e-9
# below this relative speed the closest approach is "now": the geometry does not change
STILL_MPS = 0.05


def velocity_ne(speed_mps: float, course_rad: float) -> np.ndarray:
    """(north, east) m/s of a speed over ground and a true course."""
    return np.array([speed_mps * math.cos(course_rad), speed_mps * math.sin(course_rad)])


def cpa_tcpa(rel_ne: np.ndarray, rel_vel_ne: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """CPA (m) and TCPA (s, negative once past) for (..., 2) relative positions (target
    minus own ship, north/east m) and velocities (m/s); TCPA 0 and CPA the range now where
    the two barely move apart."""
    rel = np.asarray(rel_ne, np.float64)
    vel = np.asarray(rel_vel_ne, np.float64)
    v2 = np.sum(vel * vel, axis=-1)
    moving = v2 > STILL_MPS ** 2
    tcpa = np.where(moving, -np.sum(rel * vel, axis=-1) / np.where(moving, v2, 1.0), 0.0)
    cpa = np.linalg.norm(rel + vel * tcpa[..., None], axis=-1)
    return cpa, tcpa


def own_at(own: NavState, t_ns: int) -> tuple[float, float]:
    """The own ship's (lat, lon) at ``t_ns``, dead-reckoned on its SOG/COG."""
    dt = (t_ns - own.t_ns) * _NS
    if dt == 0.0 or own.sog_mps == 0.0:
        return own.lat_deg, own.lon_deg
    v = velocity_ne(own.sog_mps, own.cog_rad) * dt
    la, lo, _ = ned_to_geodetic(np.array([[v[0], v[1], 0.0]]), own.lat_deg, own.lon_deg, 0.0)
    return float(la[0]), float(lo[0])


@dataclass(frozen=True)
class Moved:
    """Targets moved to ``t_ns``, as arrays (N,): position, velocity over ground (north,
    east m/s), whether each moves (not lost), the square of the gap each was moved over
    (0 for a lost one: its covariance does not grow), and with an own ship its north/east
    offset from the own ship at ``t_ns`` (N, 2), range, bearing, CPA and TCPA (NaN for a
    lost target); those are None without one."""

    t_ns: int
    lat_deg: np.ndarray
    lon_deg: np.ndarray
    vel_ne: np.ndarray  # (N, 2)
    moving: np.ndarray  # bool
    dt2_s2: np.ndarray
    rel_ne: np.ndarray | None = None  # (N, 2)
    range_m: np.ndarray | None = None
    bearing_rad: np.ndarray | None = None
    cpa_m: np.ndarray | None = None
    tcpa_s: np.ndarray | None = None


def move(targets: Sequence[Target], own: NavState | None, t_ns: int) -> Moved:
    """Every target at ``t_ns`` at once (what :func:`at_many` reports, as arrays).

    The move over the fraction of a second a sink extrapolates uses the ellipsoid's local
    radii (meridian M, prime vertical N at each target's latitude; over a 100 m move that
    differs from the exact ECEF round trip by nanometres), the own ship is dead-reckoned
    once, and range, bearing and the relative north/east (the tangent plane at the own
    ship then) come from one vectorised :func:`edge.geo.range_bearing`: a whole report costs
    about what one ECEF round trip a target did (a millisecond each on a loaded core, and
    bursts go out ten times a second on the event loop)."""
    n = len(targets)
    lat = np.fromiter((t.lat_deg for t in targets), np.float64, n)
    lon = np.fromiter((t.lon_deg for t in targets), np.float64, n)
    spd = np.fromiter((t.speed_mps for t in targets), np.float64, n)
    crs = np.fromiter((t.course_rad for t in targets), np.float64, n)
    dt = np.fromiter((t_ns - t.t_ns for t in targets), np.float64, n) * _NS
    moving = np.fromiter((t.status != "L" for t in targets), bool, n)
    vel = np.column_stack([spd * np.cos(crs), spd * np.sin(crs)])
    go = moving & (dt != 0.0) & (spd > 0.0)
    if go.any():
        phi = np.radians(lat)
        w = 1.0 - WGS84_E2 * np.sin(phi) ** 2
        prime = WGS84_A / np.sqrt(w)  # N
        meridian = prime * (1.0 - WGS84_E2) / w  # M
        dn = np.where(go, vel[:, 0] * dt, 0.0)
        de = np.where(go, vel[:, 1] * dt, 0.0)
        lat = np.where(go, lat + np.degrees(dn / meridian), lat)
        lon = np.where(go, lon + np.degrees(de / (prime * np.cos(phi))), lon)
        lon = np.where(go, (lon + 180.0) % 360.0 - 180.0, lon)
    out = Moved(t_ns, lat, lon, vel, moving, np.where(moving, dt * dt, 0.0))
    if own is None or n == 0:
        return out
    olat, olon = own_at(own, t_ns)
    rng, brg = range_bearing(np.full(n, olat), np.full(n, olon), lat, lon)
    rel = np.column_stack([rng * np.cos(brg), rng * np.sin(brg)])
    cpa, tcpa = cpa_tcpa(rel, vel - velocity_ne(own.sog_mps, own.cog_rad))
    return dataclasses.replace(out, rel_ne=rel, range_m=rng, bearing_rad=brg,
                               cpa_m=np.where(moving, cpa, np.nan),
                               tcpa_s=np.where(moving, tcpa, np.nan))


def at_many(targets: Sequence[Target], own: NavState | None, t_ns: int,
            cpa_limit_m: float = math.inf, tcpa_limit_s: float = math.inf) -> list[Target]:
    """Each target as it is at ``t_ns`` (:func:`at`), all at once (:func:`move`)."""
    m = move(targets, own, t_ns)
    out = []
    for i, t in enumerate(targets):
        pnn, pne, pee = t.pos_cov
        vnn, vne, vee = t.vel_cov
        d2 = float(m.dt2_s2[i])
        changes: dict[str, object] = {
            "t_ns": t_ns, "lat_deg": float(m.lat_deg[i]), "lon_deg": float(m.lon_deg[i]),
            "pos_cov": (pnn + d2 * vnn, pne + d2 * vne, pee + d2 * vee)}
        if m.range_m is not None and m.bearing_rad is not None:
            changes.update(range_m=float(m.range_m[i]), bearing_rad=float(m.bearing_rad[i]))
        if m.cpa_m is not None and m.tcpa_s is not None:
            c, tc = float(m.cpa_m[i]), float(m.tcpa_s[i])
            changes.update(cpa_m=c, tcpa_s=tc,
                           risk=bool(c <= cpa_limit_m and 0.0 <= tc <= tcpa_limit_s))
        out.append(dataclasses.replace(t, **changes))  # type: ignore[arg-type]
    return out


def at(target: Target, own: NavState | None, t_ns: int, cpa_limit_m: float = math.inf,
       tcpa_limit_s: float = math.inf) -> Target:
    """``target`` as it is at ``t_ns``: position moved on its velocity, range and bearing
    from the own ship at ``t_ns``, CPA/TCPA (and the risk flag: CPA at most
    ``cpa_limit_m`` within ``tcpa_limit_s`` ahead) from both velocities. A lost target
    (status L) keeps its last position and gets no CPA. Without ``own`` only the position
    moves. The one-target form of :func:`at_many`."""
    return at_many((target,), own, t_ns, cpa_limit_m, tcpa_limit_s)[0]
