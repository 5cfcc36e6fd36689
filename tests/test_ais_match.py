"""AisMatcher: gating on position (with the report's age) and velocity, optimal assignment,
sticky identity, the dark flag and AIS-only vessels."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from edge.ais_match import AisMatcher
from edge.config import AisConfig
from edge.geo import ned_to_geodetic
from edge.messages import AisPicture, AisVessel, NavState, Target

NS = 1_000_000_000
T = 1_750_000_000 * NS
LAT0, LON0 = 63.44, 10.40
NAV = NavState(T, LAT0, LON0, 0.0, 0.0)


def _ll(north: float, east: float) -> tuple[float, float]:
    lat, lon, _ = ned_to_geodetic(np.array([[north, east, 0.0]]), LAT0, LON0, 0.0)
    return float(lat[0]), float(lon[0])


def track(tid: int, north: float, east: float, speed: float = 0.0, course_deg: float = 0.0,
          t_ns: int = T, status: str = "T") -> Target:
    lat, lon = _ll(north, east)
    return Target(tid, tid % 100, t_ns, lat, lon, math.hypot(north, east),
                  math.atan2(east, north), math.radians(course_deg), speed, status=status,
                  pos_cov=(1.0, 0.0, 1.0), vel_cov=(0.25, 0.0, 0.25))


def vessel(mmsi: int, north: float, east: float, speed: float = 0.0, course_deg: float = 0.0,
           t_ns: int = T, name: str = "", length: float = 10.0) -> AisVessel:
    lat, lon = _ll(north, east)
    return AisVessel(mmsi, t_ns, lat, lon, speed, math.radians(course_deg), name=name,
                     msg_type=1, length_m=length, width_m=3.0)


def pics(*vessels: AisVessel, t_ns: int = T) -> dict[str, AisPicture]:
    return {"ais": AisPicture("ais", t_ns, tuple(vessels))}


def test_without_a_picture_targets_pass_unchanged():
    m = AisMatcher()
    tracks = [track(1, 50, 0)]
    out, only = m.associate(T, NAV, tracks, {})
    assert out == tracks
    assert only == []
    old = pics(vessel(257000001, 50, 0), t_ns=T - 60 * NS)  # the receiver fell silent
    out, only = m.associate(T, NAV, tracks, old)
    assert out == tracks
    assert out[0].ais == ""
    assert only == []


def test_match_carries_mmsi_and_name_others_dark_unmatched_vessels_ais_only():
    m = AisMatcher()
    tracks = [track(1, 60, 10, 4.0, 180.0), track(2, 30, -40)]
    far = vessel(257000009, 900, 900, 3.0, 45.0, name="FAR AWAY")
    out, only = m.associate(T, NAV, tracks, pics(vessel(257000001, 63, 12, 4.1, 178.0,
                                                         name="NORDLYS"), far))
    a, b = out
    assert (a.mmsi, a.ship_name, a.ais) == (257000001, "NORDLYS", "matched")
    assert (b.mmsi, b.ship_name, b.ais) == (0, "", "dark")
    assert only == [far]


def test_an_empty_picture_flags_every_track_dark():
    out, only = AisMatcher().associate(T, NAV, [track(1, 60, 10)], pics())
    assert out[0].ais == "dark"
    assert only == []


def test_an_old_report_is_moved_on_its_speed_and_course():
    m = AisMatcher()
    # reported 8 s ago, 40 m south of where the track is now, heading north at 5 m/s
    old = vessel(257000001, 60, 0, 5.0, 0.0, t_ns=T - 8 * NS)
    out, _ = m.associate(T, NAV, [track(1, 100, 0, 5.0, 0.0)], pics(old))
    assert out[0].mmsi == 257000001
    c = m.costs(T, NAV, [track(1, 100, 0, 5.0, 0.0)], [old])
    assert c.pos[0, 0] < 1.0
    # the same report standing still would be 40 m off: outside the gate
    still = dataclasses.replace(old, sog_mps=0.0)
    out, only = AisMatcher().associate(T, NAV, [track(1, 100, 0, 5.0, 0.0)], pics(still))
    assert out[0].ais == "dark"
    assert only == [still]


def test_velocities_must_agree_for_moving_targets():
    opposite = vessel(257000001, 50, 0, 5.0, 180.0)
    out, only = AisMatcher().associate(T, NAV, [track(1, 50, 0, 5.0, 0.0)], pics(opposite))
    assert out[0].ais == "dark"
    assert only == [opposite]
    slow = vessel(257000001, 50, 0, 0.3, 200.0)  # both barely moving: the course is noise
    out, _ = AisMatcher().associate(T, NAV, [track(1, 50, 0, 0.4, 10.0)], pics(slow))
    assert out[0].ais == "matched"


def test_one_mmsi_on_one_track_the_better_one():
    tracks = [track(1, 50, 8, 3.0, 90.0), track(2, 50, 2, 3.0, 90.0)]
    out, _ = AisMatcher().associate(T, NAV, tracks, pics(vessel(257000001, 50, 0, 3.0, 90.0)))
    assert [t.mmsi for t in out] == [0, 257000001]
    # two vessels, two tracks, crossing candidates: the assignment minimises the total
    vs = pics(vessel(257000001, 50, 0, 3.0, 90.0), vessel(257000002, 50, 10, 3.0, 90.0))
    out, only = AisMatcher().associate(T, NAV, tracks, vs)
    assert [t.mmsi for t in out] == [257000002, 257000001]
    assert only == []


def test_identity_is_sticky_within_the_loose_gate_and_released_after_release_s():
    cfg = AisConfig(release_s=3.0)
    m = AisMatcher(cfg)
    v = vessel(257000001, 50, 0, name="NORDLYS")
    out, _ = m.associate(T, NAV, [track(1, 50, 0)], pics(v))
    assert out[0].mmsi == 257000001
    # the track's centre jumps east (a new view of the hull): past the gate, in the keep
    # gate; the antenna may be anywhere across the 3 m beam (the track has no extent)
    sigma2 = cfg.sigma_m ** 2 + cfg.track_sigma_m ** 2 + 1.0
    excess = math.sqrt(0.5 * (cfg.gate_chi2 + cfg.keep_chi2) * sigma2)
    east = 3.0 + excess
    assert cfg.gate_chi2 < excess ** 2 / sigma2 < cfg.keep_chi2
    fresh = AisMatcher(cfg).associate(T, NAV, [track(1, 50, east)], pics(v))[0]
    assert fresh[0].ais == "dark"  # a new pair would not be made there
    for k in range(1, 6):
        out, only = m.associate(T + k * NS, NAV, [track(1, 50, east)],
                                pics(dataclasses.replace(v, t_ns=T + k * NS), t_ns=T + k * NS))
        assert out[0].mmsi == 257000001
        assert only == []
    # out of the keep gate: held for release_s, then released
    far = 3.0 + excess * 2
    for k in range(6, 13):
        out, only = m.associate(T + k * NS, NAV, [track(1, 50, far)],
                                pics(dataclasses.replace(v, t_ns=T + k * NS), t_ns=T + k * NS))
        held = k - 6 <= cfg.release_s
        assert (out[0].mmsi == 257000001) == held, k
        assert (only == []) == held
    assert m.counters["released"] == 1


def test_a_newcomer_does_not_steal_a_kept_identity():
    m = AisMatcher()
    v = vessel(257000001, 50, 0, 2.0, 90.0)
    m.associate(T, NAV, [track(1, 50, 4, 2.0, 90.0)], pics(v))
    out, _ = m.associate(T + NS, NAV, [track(1, 50, 6, 2.0, 90.0), track(2, 50, 0.5, 2.0, 90.0)],
                         pics(v))
    assert [t.mmsi for t in out] == [257000001, 0]
    assert [t.ais for t in out] == ["matched", "dark"]


def test_a_vanished_track_frees_its_mmsi():
    m = AisMatcher()
    v = vessel(257000001, 50, 0)
    m.associate(T, NAV, [track(1, 50, 0)], pics(v))
    out, only = m.associate(T + NS, NAV, [track(2, 50, 1)], pics(v))
    assert out[0].mmsi == 257000001
    assert only == []
    assert m.bindings == {2: 257000001}


def test_the_latest_report_of_an_mmsi_heard_by_two_receivers_wins():
    a = vessel(257000001, 50, 0, t_ns=T - 5 * NS, name="OLD")
    b = vessel(257000001, 50, 0, t_ns=T - NS, name="NEW")
    two = {"ais1": AisPicture("ais1", T, (a,)), "ais2": AisPicture("ais2", T, (b,))}
    out, only = AisMatcher().associate(T, NAV, [track(1, 50, 0)], two)
    assert out[0].ship_name == "NEW"
    assert only == []


@pytest.mark.parametrize("n", [0, 1, 40])
def test_many_or_no_tracks(n):
    rng = np.random.default_rng(n)
    tracks = [track(i, *rng.uniform(-500, 500, 2)) for i in range(n)]
    vs = [vessel(257000000 + i, *rng.uniform(-500, 500, 2)) for i in range(30)]
    out, only = AisMatcher().associate(T, NAV, tracks, pics(*vs))
    assert len(out) == n
    matched = [t.mmsi for t in out if t.mmsi]
    assert len(matched) == len(set(matched))
    assert len(only) + len(matched) == 30



def test_without_a_nav_state_the_pipeline_forwards_every_vessel_as_ais_only():
    """No nav state: no track is placed, but AIS vessels carry their own positions, so all
    of them go out (AIS-only), and the tracks' pairs are kept for the nav's return."""
    from edge.config import validate_config
    from edge.messages import Bundle
    from edge.pipeline import Pipeline
    from edge.plugins import build_registry
    from edge.strategy import StageClock
    from tests.test_fusion_levels import FourLevels, cloud

    config = validate_config({"sensors": {"lidar": {"driver": "hesai_xt32"}}},
                             build_registry(load_entry_points=False))
    pipe = Pipeline(config, FourLevels(config.strategy))
    m = pipe.ais
    m.associate(T, NAV, [track(1, 50, 0)], pics(vessel(257000001, 50, 0)))
    assert m.bindings == {1: 257000001}  # a pair made while the nav state was there

    def tick(extras: dict[str, AisPicture]):
        return pipe.run_tick(Bundle(T + NS, {"lidar": cloud("lidar", T + NS)}, None,
                                    extras={"ais": extras}), 0, StageClock())

    a, b = vessel(257000002, 900, 0, t_ns=T + NS), vessel(257000001, 50, 0, t_ns=T + NS)
    report = tick(pics(a, b, t_ns=T + NS))
    assert report.own is None
    assert report.targets == ()
    assert [v.mmsi for v in report.ais] == [257000001, 257000002]
    assert m.bindings == {1: 257000001}  # untouched
    assert tick(pics(a, t_ns=T - 60 * NS)).ais == ()  # the receiver fell silent
    assert tick({}).ais == ()


def test_the_antenna_may_be_anywhere_on_the_hull_but_not_beside_it():
    """A 60 m ship whose antenna is 20 m aft of its centre, its track centred on the 24 m of
    hull the LiDAR sees near the bow: matched (the antenna is on the hull they could share);
    a sailing boat 40 m abeam of the ship on the same heading is not the ship, however loose
    a centre-to-centre gate would have been."""
    m = AisMatcher()
    ship = AisVessel(257000002, T, *_ll(100.0, 0.0), 3.0, math.radians(90.0),
                     name="NORDIC STAR", msg_type=1, length_m=60.0, width_m=12.0)
    seen = dataclasses.replace(track(6, 100.0, 38.0, 3.0, 90.0), length_m=24.0, width_m=8.0,
                               orientation_rad=math.radians(90.0))
    boat = dataclasses.replace(track(5, 140.0, 5.0, 3.0, 90.0), length_m=9.0, width_m=3.0,
                               orientation_rad=math.radians(90.0))
    out, only = m.associate(T, NAV, [seen, boat], pics(ship))
    assert {t.track_id: t.mmsi for t in out} == {6: 257000002, 5: 0}
    assert only == []
    out, only = AisMatcher().associate(T, NAV, [boat], pics(ship))
    assert out[0].ais == "dark"
    assert [v.mmsi for v in only] == [257000002]


def _ne(t: Target) -> np.ndarray:
    from edge.geo import geodetic_to_ned

    return np.asarray(geodetic_to_ned(t.lat_deg, t.lon_deg, 0.0, LAT0, LON0, 0.0)).reshape(-1)[:2]


@pytest.mark.parametrize("ais_error_m", [0.0, 6.0, -25.0])
def test_a_matched_track_reports_the_whole_ais_hull_over_the_part_it_sees(ais_error_m):
    """The ship of the test above: 60 x 12 m heading east, its hull centre at (100, 20), the
    antenna 20 m aft of it (to_bow 50) and 2 m to port of the middle (to_port 4); the LiDAR
    sees the 24 m nearest the bow, centred at (100, 38). Matched, the track reports the
    60 m hull: where the antenna's offsets put it, however far the AIS position is off along
    the hull, never so far that the part seen falls outside it."""
    true_centre = np.array([100.0, 20.0])
    antenna = true_centre + np.array([2.0, -20.0 + ais_error_m])  # 2 m to port: north
    ship = AisVessel(257000002, T, *_ll(*antenna), 3.0, math.radians(90.0),
                     heading_rad=math.radians(90.0), name="NORDIC STAR", msg_type=1,
                     length_m=60.0, width_m=12.0, to_bow_m=50.0, to_port_m=4.0)
    seen = dataclasses.replace(track(6, 100.0, 38.0, 3.0, 90.0), length_m=24.0, width_m=12.0,
                               orientation_rad=math.radians(90.0))
    out, _ = AisMatcher().associate(T, NAV, [seen], pics(ship))
    (t,) = out
    assert t.mmsi == 257000002
    assert (t.length_m, t.width_m) == (60.0, 12.0)
    assert t.orientation_rad == pytest.approx(math.radians(90.0))
    centre = _ne(t)
    assert centre[0] == pytest.approx(100.0, abs=0.01)  # across: the seen part fills the width
    # along: the AIS centre, moved no more than needed to cover 26..50 m east
    expected_east = float(np.clip(20.0 + ais_error_m, 50.0 - 30.0, 26.0 + 30.0))
    assert centre[1] == pytest.approx(expected_east, abs=0.01)
    assert t.range_m == pytest.approx(float(np.hypot(*centre)), abs=0.01)
    assert math.degrees(t.bearing_rad) == pytest.approx(
        math.degrees(math.atan2(centre[1], centre[0])), abs=0.01)


def test_a_track_that_sees_the_whole_hull_keeps_its_own_and_the_hull_is_optional():
    ship = AisVessel(257000002, T, *_ll(100.0, 20.0), 3.0, math.radians(90.0),
                     name="NORDIC STAR", msg_type=1, length_m=60.0, width_m=12.0)
    whole = dataclasses.replace(track(6, 100.0, 21.0, 3.0, 90.0), length_m=61.0, width_m=12.0,
                                orientation_rad=math.radians(90.0))
    (t,), _ = AisMatcher().associate(T, NAV, [whole], pics(ship))
    assert t.mmsi == 257000002
    assert (t.lat_deg, t.lon_deg, t.length_m) == (whole.lat_deg, whole.lon_deg, 61.0)
    part = dataclasses.replace(whole, length_m=20.0)
    (t,), _ = AisMatcher(AisConfig(hull_from_ais=False)).associate(T, NAV, [part], pics(ship))
    assert t.mmsi == 257000002
    assert (t.lat_deg, t.lon_deg, t.length_m) == (part.lat_deg, part.lon_deg, 20.0)
