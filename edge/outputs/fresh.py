"""Every target of a burst moved to the send instant at once: :func:`edge.target_motion.at`
over a whole report, vectorised.

``target_motion.at`` goes through ECEF for each target (about 1 ms each on a loaded core
here, so a 10 Hz burst of 30 targets cost a third of the event loop). :func:`at_many` gives
the same targets (positions within a micrometre, range/bearing/CPA/TCPA the same maths):
the move over the fraction of a second a sink extrapolates uses the ellipsoid's local radii
(meridian M, prime vertical N at each target's latitude; over a 100 m move that differs
from the exact ECEF round trip by nanometres), the own ship is dead-reckoned once, and
range, bearing and the relative north/east come from one vectorised
:func:`edge.geo.range_bearing`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np

from edge.geo import WGS84_A, WGS84_E2, range_bearing
from edge.messages import NavState, Target
from edge.target_motion import cpa_tcpa, own_at, velocity_ne

_NS = 1e-9


def at_many(targets: Sequence[Target], own: NavState | None, t_ns: int,
            cpa_limit_m: float = math.inf, tcpa_limit_s: float = math.inf) -> list[Target]:
    """``[target_motion.at(t, own, t_ns, cpa_limit_m, tcpa_limit_s) for t in targets]``."""
    n = len(targets)
    if n == 0:
        return []
    lat = np.fromiter((t.lat_deg for t in targets), np.float64, n)
    lon = np.fromiter((t.lon_deg for t in targets), np.float64, n)
    spd = np.fromiter((t.speed_mps for t in targets), np.float64, n)
    crs = np.fromiter((t.course_rad for t in targets), np.float64, n)
    dt = np.fromiter((t_ns - t.t_ns for t in targets), np.float64, n) * _NS
    moving = np.fromiter((t.status != "L" for t in targets), bool, n)
    vn, ve = spd * np.cos(crs), spd * np.sin(crs)
    go = moving & (dt != 0.0) & (spd > 0.0)
    phi = np.radians(lat)
    w = 1.0 - WGS84_E2 * np.sin(phi) ** 2
    prime = WGS84_A / np.sqrt(w)  # N
    meridian = prime * (1.0 - WGS84_E2) / w  # M
    dn = np.where(go, vn * dt, 0.0)
    de = np.where(go, ve * dt, 0.0)
    lat = np.where(go, lat + np.degrees(dn / meridian), lat)
    lon = np.where(go, lon + np.degrees(de / (prime * np.cos(phi))), lon)
    lon = (lon + 180.0) % 360.0 - 180.0
    dt2 = np.where(moving, dt * dt, 0.0)
    rng = brg = cpa = tcpa = None
    if own is not None:
        olat, olon = own_at(own, t_ns)
        rng, brg = range_bearing(np.full(n, olat), np.full(n, olon), lat, lon)
        rel = np.column_stack([rng * np.cos(brg), rng * np.sin(brg)])
        rel_vel = np.column_stack([vn, ve]) - velocity_ne(own.sog_mps, own.cog_rad)
        cpa, tcpa = cpa_tcpa(rel, rel_vel)
    out = []
    for i, t in enumerate(targets):
        pnn, pne, pee = t.pos_cov
        vnn, vne, vee = t.vel_cov
        d2 = float(dt2[i])
        changes: dict[str, object] = {
            "t_ns": t_ns, "lat_deg": float(lat[i]), "lon_deg": float(lon[i]),
            "pos_cov": (pnn + d2 * vnn, pne + d2 * vne, pee + d2 * vee)}
        if rng is not None and brg is not None and cpa is not None and tcpa is not None:
            changes.update(range_m=float(rng[i]), bearing_rad=float(brg[i]))
            if moving[i]:
                c, tc = float(cpa[i]), float(tcpa[i])
                changes.update(cpa_m=c, tcpa_s=tc,
                               risk=bool(c <= cpa_limit_m and 0.0 <= tc <= tcpa_limit_s))
            else:
                changes.update(cpa_m=math.nan, tcpa_s=math.nan, risk=False)
        out.append(dataclasses.replace(t, **changes))  # type: ignore[arg-type]
    return out
