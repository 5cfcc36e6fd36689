"""A target moved to another instant, and its closest point of approach (CPA/TCPA).

Every sink describes the world at the instant it sends (DESIGN, "Outputs"): the report's
targets are at the tick's time, the own ship at the nav state's. :func:`at` moves both to
the send instant on their velocities over ground (the tracker's constant-velocity model,
the nav state's SOG/COG), recomputes range and bearing from where the own ship is then, and
CPA/TCPA from the two velocities. The position covariance grows with the velocity's over
the gap (``P + dt^2 V``, the prediction without process noise: a lower bound, honest for the
fraction of a second a sink extrapolates).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from edge.geo import geodetic_to_ned, ned_to_geodetic, range_bearing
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


def at(target: Target, own: NavState | None, t_ns: int, cpa_limit_m: float = math.inf,
       tcpa_limit_s: float = math.inf) -> Target:
    """``target`` as it is at ``t_ns``: position moved on its velocity, range and bearing
    from the own ship at ``t_ns``, CPA/TCPA (and the risk flag: CPA at most
    ``cpa_limit_m`` within ``tcpa_limit_s`` ahead) from both velocities. A lost target
    (status L) keeps its last position and gets no CPA. Without ``own`` only the position
    moves."""
    dt = (t_ns - target.t_ns) * _NS
    lat, lon = target.lat_deg, target.lon_deg
    vel = velocity_ne(target.speed_mps, target.course_rad)
    moving = target.status != "L"
    if moving and dt != 0.0 and target.speed_mps > 0.0:
        d = vel * dt
        la, lo, _ = ned_to_geodetic(np.array([[d[0], d[1], 0.0]]), lat, lon, 0.0)
        lat, lon = float(la[0]), float(lo[0])
    pnn, pne, pee = target.pos_cov
    vnn, vne, vee = target.vel_cov
    dt2 = dt * dt if moving else 0.0
    changes: dict[str, object] = {
        "t_ns": t_ns, "lat_deg": lat, "lon_deg": lon,
        "pos_cov": (pnn + dt2 * vnn, pne + dt2 * vne, pee + dt2 * vee)}
    if own is not None:
        olat, olon = own_at(own, t_ns)
        rng, brg = range_bearing(olat, olon, lat, lon)
        changes.update(range_m=float(rng), bearing_rad=float(brg))
        if moving:
            ned = np.asarray(geodetic_to_ned(np.array([lat]), np.array([lon]), np.zeros(1),
                                             olat, olon, 0.0))[0, :2]
            rel_vel = vel - velocity_ne(own.sog_mps, own.cog_rad)
            cpa, tcpa = cpa_tcpa(ned, rel_vel)
            c, tc = float(cpa), float(tcpa)
            changes.update(cpa_m=c, tcpa_s=tc,
                           risk=bool(c <= cpa_limit_m and 0.0 <= tc <= tcpa_limit_s))
        else:
            changes.update(cpa_m=math.nan, tcpa_s=math.nan, risk=False)
    return dataclasses.replace(target, **changes)  # type: ignore[arg-type]
