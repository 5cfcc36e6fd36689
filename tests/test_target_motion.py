"""edge.target_motion: targets moved to a sink's send instant, all at once (``move``,
``at_many``) and one at a time (``at``), against the exact ECEF round trip."""

from __future__ import annotations

import dataclasses
import math
import random

import numpy as np
import pytest

from edge import geo
from edge.messages import NavState, Target
from edge.target_motion import at, at_many, cpa_tcpa, move, own_at, velocity_ne

NS = 1_000_000_000
T = 1_748_779_200 * NS  # 2025-06-01T12:00:00Z
OWN = NavState(t_ns=T, lat_deg=63.43677, lon_deg=10.39215, alt_m=2.1,
               heading_rad=math.radians(85.5), sog_mps=3.0, cog_rad=math.radians(90.0))


def target(track_id: int, ned: tuple[float, float], course_deg: float = 0.0,
           speed: float = 0.0, **kw: object) -> Target:
    la, lo, _ = geo.ned_to_geodetic(np.array([ned[0], ned[1], 0.0]), OWN.lat_deg, OWN.lon_deg)
    rng, brg = geo.range_bearing(OWN.lat_deg, OWN.lon_deg, float(la[0]), float(lo[0]))
    fields: dict[str, object] = dict(
        track_id=track_id, number=track_id % 100, t_ns=T, lat_deg=float(la[0]),
        lon_deg=float(lo[0]), range_m=rng, bearing_rad=brg,
        course_rad=math.radians(course_deg), speed_mps=speed, class_name="motor_boat",
        status="T", seen_t_ns=T - 100_000_000)
    fields.update(kw)
    return Target(**fields)  # type: ignore[arg-type]


def exact_at(target: Target, own: NavState | None, t_ns: int, cpa_limit_m: float = math.inf,
             tcpa_limit_s: float = math.inf) -> Target:
    """The reference: one target moved through ECEF (ned_to_geodetic at its position),
    range/bearing and the relative north/east from the own ship's dead-reckoned fix."""
    dt = (t_ns - target.t_ns) * 1e-9
    lat, lon = target.lat_deg, target.lon_deg
    vel = velocity_ne(target.speed_mps, target.course_rad)
    moving = target.status != "L"
    if moving and dt != 0.0 and target.speed_mps > 0.0:
        d = vel * dt
        la, lo, _ = geo.ned_to_geodetic(np.array([[d[0], d[1], 0.0]]), lat, lon, 0.0)
        lat, lon = float(la[0]), float(lo[0])
    pnn, pne, pee = target.pos_cov
    vnn, vne, vee = target.vel_cov
    dt2 = dt * dt if moving else 0.0
    changes: dict[str, object] = {
        "t_ns": t_ns, "lat_deg": lat, "lon_deg": lon,
        "pos_cov": (pnn + dt2 * vnn, pne + dt2 * vne, pee + dt2 * vee)}
    if own is not None:
        olat, olon = own_at(own, t_ns)
        rng, brg = geo.range_bearing(olat, olon, lat, lon)
        changes.update(range_m=float(rng), bearing_rad=float(brg))
        if moving:
            ned = geo.geodetic_to_ned(np.array([lat]), np.array([lon]), np.zeros(1),
                                      olat, olon, 0.0)[0, :2]
            cpa, tcpa = cpa_tcpa(ned, vel - velocity_ne(own.sog_mps, own.cog_rad))
            c, tc = float(cpa), float(tcpa)
            changes.update(cpa_m=c, tcpa_s=tc,
                           risk=bool(c <= cpa_limit_m and 0.0 <= tc <= tcpa_limit_s))
        else:
            changes.update(cpa_m=math.nan, tcpa_s=math.nan, risk=False)
    return dataclasses.replace(target, **changes)  # type: ignore[arg-type]


def random_targets(n: int = 40, seed: int = 4) -> list[Target]:
    rnd = random.Random(seed)
    return [target(i, (rnd.uniform(-2000, 2000), rnd.uniform(-2000, 2000)),
                   course_deg=rnd.uniform(0, 360), speed=rnd.uniform(0, 12),
                   status=rnd.choice("TTQL"), t_ns=T - rnd.randint(0, 900_000_000),
                   pos_cov=(1.0, 0.2, 2.0), vel_cov=(0.1, 0.0, 0.3)) for i in range(n)]


def test_at_many_is_the_exact_move_of_each_target() -> None:
    targets = random_targets()
    now = T + 123_000_000
    for own in (OWN, None):
        for a, b in zip((exact_at(t, own, now, 100, 300) for t in targets),
                        at_many(targets, own, now, 100, 300), strict=True):
            assert b.lat_deg == pytest.approx(a.lat_deg, abs=1e-9)
            assert b.lon_deg == pytest.approx(a.lon_deg, abs=1e-9)
            assert b.range_m == pytest.approx(a.range_m, abs=1e-3)
            assert b.bearing_rad == pytest.approx(a.bearing_rad, abs=1e-7)
            assert b.cpa_m == pytest.approx(a.cpa_m, abs=1e-3, nan_ok=True)
            assert b.tcpa_s == pytest.approx(a.tcpa_s, abs=1e-3, nan_ok=True)
            assert (b.risk, b.t_ns) == (a.risk, a.t_ns)
            assert b.pos_cov == pytest.approx(a.pos_cov)
    assert at_many([], OWN, now) == []


def test_at_is_the_one_target_form_of_at_many() -> None:
    targets = random_targets(12, seed=9)
    now = T + 480_000_000
    for own in (OWN, None):
        one = [repr(at(t, own, now, 100, 300)) for t in targets]  # repr: nan == nan
        assert one == [repr(t) for t in at_many(targets, own, now, 100, 300)]


def test_move_gives_the_offsets_from_the_own_ship_at_the_instant() -> None:
    targets = random_targets(20, seed=2)
    now = T + 700_000_000
    m = move(targets, OWN, now)
    assert m.rel_ne is not None
    assert m.range_m is not None
    assert m.bearing_rad is not None
    olat, olon = own_at(OWN, now)
    ned = geo.geodetic_to_ned(m.lat_deg, m.lon_deg, np.zeros(len(targets)), olat, olon)
    assert m.rel_ne == pytest.approx(ned[:, :2], abs=1e-3)
    assert m.range_m == pytest.approx(np.hypot(ned[:, 0], ned[:, 1]), abs=1e-3)
    lost = np.array([t.status == "L" for t in targets])
    assert np.isnan(m.cpa_m[lost]).all()
    assert np.isfinite(m.cpa_m[~lost]).all()
    bare = move(targets, None, now)
    assert bare.rel_ne is None
    assert bare.cpa_m is None
    assert bare.lat_deg == pytest.approx(m.lat_deg)


def test_a_lost_target_stays_put_and_a_moving_one_grows_its_covariance() -> None:
    now = T + 2 * NS
    going = target(1, (100.0, 0.0), course_deg=90.0, speed=5.0, pos_cov=(1.0, 0.0, 1.0),
                   vel_cov=(0.5, 0.0, 0.5))
    gone = dataclasses.replace(going, track_id=2, status="L")
    g, l_ = at_many([going, gone], OWN, now)
    assert (l_.lat_deg, l_.lon_deg, l_.pos_cov) == (gone.lat_deg, gone.lon_deg, gone.pos_cov)
    assert l_.risk is False
    assert math.isnan(l_.cpa_m)
    north, east = geo.geodetic_to_ned(g.lat_deg, g.lon_deg, 0.0, going.lat_deg,
                                      going.lon_deg)[0, :2]
    # 10 m along the parallel: the parallel curves off the tangent plane's east by
    # d^2 tan(lat) / 2R, 16 um here
    assert (north, east) == pytest.approx((0.0, 10.0), abs=1e-4)
    assert g.pos_cov == pytest.approx((3.0, 0.0, 3.0))  # P + dt^2 V over 2 s
