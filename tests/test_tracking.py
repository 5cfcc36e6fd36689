"""The Kalman tracker: numbers stable, M-of-N and ARPA continuity, Q/T/L, the filter against
filterpy's, partial sightings, camera-only measurements, fragments, class votes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from edge.config import TrackerConfig
from edge.geo import ned_to_geodetic
from edge.messages import NavState
from edge.tracking import GeoDetection, KalmanTracker

OWN = NavState(t_ns=0, lat_deg=63.44, lon_deg=10.40, alt_m=0.0, heading_rad=0.0)


def det(n, e):
    lat, lon, _ = ned_to_geodetic(np.array([[n, e, 0.0]]), OWN.lat_deg, OWN.lon_deg, 0.0)
    return GeoDetection(float(lat[0]), float(lon[0]), 100)


def test_numbers_are_stable_and_motion_is_estimated():
    tr = KalmanTracker(TrackerConfig(gate_m=8, max_age_s=2, confirm_hits=2))
    seen = {}
    for k in range(80):
        t = k * 100_000_000
        out = tr.update(t, OWN, [det(50 + 0.2 * k, 0), det(0, 80 - 0.3 * k)])
        for target in out:
            seen.setdefault(math.cos(target.bearing_rad) > 0.7, set()).add(target.number)
    assert len(seen) == 2
    assert all(len(v) == 1 for v in seen.values())
    first = [t for t in out if math.cos(t.bearing_rad) > 0.99][0]
    assert math.isclose(first.speed_mps, 2.0, rel_tol=0.15)
    assert math.cos(first.course_rad) > 0.99
    assert math.isclose(first.range_m, 50 + 0.2 * 79, abs_tol=0.3)


def test_unconfirmed_tracks_are_not_reported_and_lost_once():
    tr = KalmanTracker(TrackerConfig(gate_m=5, max_age_s=0.5, confirm_hits=3))
    assert tr.update(0, OWN, [det(30, 30)]) == []
    assert tr.update(100_000_000, OWN, [det(30, 30)]) == []
    out = tr.update(200_000_000, OWN, [det(30, 30)])
    assert [t.status for t in out] == ["Q"]  # confirmed; its velocity not settled yet
    # a far detection starts a second track, which is not reported yet
    assert [t.number for t in tr.update(300_000_000, OWN, [det(30, 30), det(-60, 0)])] == \
        [out[0].number]


def test_lost_reported_exactly_once():
    tr = KalmanTracker(TrackerConfig(gate_m=5, max_age_s=0.5, confirm_hits=1))
    tr.update(0, OWN, [det(30, 30)])
    assert [t.status for t in tr.update(1_000_000_000, OWN, [])] == ["L"]
    assert tr.update(1_100_000_000, OWN, []) == []


def test_a_fragment_within_a_long_hull_does_not_start_a_target():
    tr = KalmanTracker(TrackerConfig(gate_m=5, max_age_s=2, confirm_hits=1, fragment_m=3))
    def ship():
        d = det(100, 0)
        d.length_m = 20.0
        return d

    for k in range(10):  # seen whole for a second: its centre known to LiDAR grade
        tr.update(k * 100_000_000, OWN, [ship()])
    bow = det(100, 11)  # 11 m from the centre: inside the hull's 10 m half-length + 3 m
    out = tr.update(1_000_000_000, OWN, [ship(), bow])
    assert len(out) == 1
    far = det(100, 16)
    assert len(tr.update(1_100_000_000, OWN, [ship(), far])) == 2


def test_the_class_is_voted_over_sightings():
    tr = KalmanTracker(TrackerConfig(gate_m=5, max_age_s=2, confirm_hits=1))
    seen = []
    for k, (cls, p) in enumerate([("sailing_boat", 0.9), ("motor_boat", 0.6),
                                  ("sailing_boat", 0.8), ("motor_boat", 0.55)]):
        d = det(40, 10)
        d.class_name, d.class_prob = cls, p
        seen += [t.class_name for t in tr.update(k * 100_000_000, OWN, [d])]
    assert seen == ["sailing_boat"] * 4


def test_a_young_track_learns_a_ships_speed_as_least_squares_would():
    """After 1 s of jittery sightings (10 Hz, +-0.7 m) of a ship doing 3 m/s, the filter's
    speed is the least-squares fit's over the same sightings (the optimum for constant
    velocity) and its position within 0.3 m (median of 40 tracks)."""
    rng = np.random.default_rng(5)
    errors, speeds, fits = [], [], []
    for _ in range(40):
        tr = KalmanTracker(TrackerConfig(gate_m=8, max_age_s=2, confirm_hits=2))
        jitter = rng.uniform(-0.7, 0.7, (11, 2))
        for k in range(11):
            out = tr.update(k * 100_000_000, OWN,
                            [det(60 + 0.3 * k + jitter[k, 0], 20 + jitter[k, 1])])
        (target,) = out
        speeds.append(target.speed_mps)
        fits.append(np.polyfit(np.arange(11) * 0.1, 0.3 * np.arange(11) + jitter[:, 0], 1)[0])
        n = target.range_m * math.cos(target.bearing_rad)
        e = target.range_m * math.sin(target.bearing_rad)
        errors.append(math.hypot(n - 63.0, e - 20.0))
    # within the shrink of the start's velocity prior (init_speed_sigma_mps 5 m/s against the
    # fit's ~1 m/s: 4 %)
    assert abs(np.median(speeds) - np.median(fits)) < 0.15, (np.median(speeds), np.median(fits))
    assert abs(np.median(speeds) - 3.0) < 0.25
    assert np.median(errors) < 0.3, np.median(errors)


def test_a_partial_sighting_of_a_long_ship_moves_its_track_little():
    """A 30 m ship seen whole, then once only as a 6 m superstructure 4 m off its centre:
    that centre may lie anywhere along the 24 m unseen, so the track moves under a quarter
    as far as a whole sighting at that place moves it."""
    def run(length_m: float) -> float:
        tr = KalmanTracker(TrackerConfig(gate_m=12, max_age_s=2, confirm_hits=1, fragment_m=3))
        whole = det(100, 0)
        whole.length_m = 30.0
        for k in range(12):
            tr.update(k * 100_000_000, OWN, [whole])
        part = det(104, 0)
        part.length_m = length_m
        (target,) = tr.update(12 * 100_000_000, OWN, [part])
        return target.range_m - 100.0

    full, partial = run(30.0), run(6.0)
    assert full > 0.5
    assert 0.0 <= partial < full / 4


def cam_det(n, e, sigma_m):
    d = det(n, e)
    return GeoDetection(d.lat_deg, d.lon_deg, 0, "motor_boat", 6.0, 0.8, source="camera",
                        sigma_m=sigma_m)


def test_a_camera_only_detection_joins_the_track_its_range_error_allows():
    """A camera-only range is metres uncertain: 18 m off a LiDAR track with sigma 8 m it is
    that obstacle (gate widened to 3 sigma), not a new target; the track says what saw it."""
    tr = KalmanTracker(TrackerConfig(gate_m=8, max_age_s=2, confirm_hits=2))
    for k in range(3):
        out = tr.update(k * 100_000_000, OWN, [det(80, 0)])
    assert [t.source for t in out] == ["lidar"]
    number = out[0].number
    for k in range(3, 8):  # the LiDAR loses it: the camera's box carries the track
        out = tr.update(k * 100_000_000, OWN, [cam_det(98, 0, 8.0)])
    assert [(t.number, t.source) for t in out] == [(number, "camera")]
    # a camera-only detection beside a track (not matched: another took it) is a fragment
    tr2 = KalmanTracker(TrackerConfig(gate_m=8, max_age_s=2, confirm_hits=2))
    for k in range(6):
        out = tr2.update(k * 100_000_000, OWN, [det(80, 0), cam_det(100, 4, 10.0)])
    assert len(out) == 1
    # with a LiDAR-grade sigma the same offset is a second target
    tr3 = KalmanTracker(TrackerConfig(gate_m=8, max_age_s=2, confirm_hits=2))
    for k in range(6):
        out = tr3.update(k * 100_000_000, OWN, [det(80, 0), cam_det(100, 4, 0.0)])
    assert len(out) == 2


def test_a_camera_only_detection_never_moves_a_track_the_lidar_holds():
    """Far out a camera-only range is tens of metres uncertain (sigma 80 m at 230 m): a track
    a LiDAR detection placed moments ago is not pulled by it (it is that obstacle's
    fragment)."""
    tr = KalmanTracker(TrackerConfig(gate_m=8, max_age_s=2, confirm_hits=2))
    for k in range(4):
        out = tr.update(k * 100_000_000, OWN, [det(200, 0), cam_det(230, 0, 80.0)])
    assert len(out) == 1
    assert out[0].source == "lidar"
    assert math.isclose(out[0].range_m, 200.0, abs_tol=0.5)
    # 80 m off with sigma 10 m: beyond its 3 sigma from any track, a target of its own
    tr2 = KalmanTracker(TrackerConfig(gate_m=8, max_age_s=2, confirm_hits=2))
    for k in range(4):
        out = tr2.update(k * 100_000_000, OWN, [det(120, 0), cam_det(200, 0, 10.0)])
    assert len(out) == 2


def test_camera_only_targets_side_by_side_are_two_however_uncertain_their_ranges():
    """With the LiDAR dead, a buoy 10 m beside a boat at 90 m: both ranges are +-36 m (3
    sigma) but their bearings are 6 deg apart, so the buoy's box is not the boat's
    fragment; a box at the boat's own bearing 20 m further out still is."""
    def buoy(n: float, e: float, sigma_m: float) -> GeoDetection:
        d = cam_det(n, e, sigma_m)
        return GeoDetection(d.lat_deg, d.lon_deg, 0, "buoy", 1.0, 0.8, source="camera",
                            sigma_m=sigma_m)

    tr = KalmanTracker(TrackerConfig(gate_m=8, max_age_s=2, confirm_hits=2))
    for k in range(6):
        out = tr.update(k * 100_000_000, OWN, [cam_det(90, 0, 12.0), buoy(90, 10, 12.0)])
    assert sorted(t.class_name for t in out) == ["buoy", "motor_boat"]
    tr2 = KalmanTracker(TrackerConfig(gate_m=8, max_age_s=2, confirm_hits=2))
    for k in range(6):
        out = tr2.update(k * 100_000_000, OWN, [cam_det(90, 0, 12.0), buoy(110, 1, 12.0)])
    assert [t.class_name for t in out] == ["motor_boat"]


def test_a_track_a_camera_placed_is_taken_over_by_the_lidar_when_it_reaches_it():
    """A boat at 125 m first seen by the camera alone, its range 10 m long (sigma 8 m): when
    the LiDAR's detections arrive at its true place they are that target (same number, now
    LiDAR-grade at the LiDAR's position), not a second one beside a phantom."""
    tr = KalmanTracker(TrackerConfig(gate_m=8, max_age_s=2, confirm_hits=2))
    for k in range(5):
        out = tr.update(k * 100_000_000, OWN, [cam_det(135, 0, 8.0)])
    assert [t.source for t in out] == ["camera"]
    number = out[0].number
    for k in range(5, 9):
        out = tr.update(k * 100_000_000, OWN, [det(125, 0)])
        assert [(t.number, t.source) for t in out] == [(number, "lidar")]
    assert math.isclose(out[0].range_m, 125.0, abs_tol=0.5)
    # once LiDAR-grade, the track is not as loose: a LiDAR detection 20 m on is another target
    for k in range(9, 13):
        out = tr.update(k * 100_000_000, OWN, [det(125, 0), det(145, 0)])
    assert len(out) == 2


def test_the_filter_is_filterpys_kalman_filter():
    """One LiDAR track's state and covariance scan by scan equal filterpy's KalmanFilter with
    the same constant-velocity model (continuous white-acceleration noise) and the Joseph
    update (the oracle: an independent, well-used implementation)."""
    from filterpy.common import Q_continuous_white_noise
    from filterpy.kalman import KalmanFilter

    cfg = TrackerConfig(gate_m=8, max_age_s=2, confirm_hits=2, huber_k=1e6, motion_model="cv")
    tr = KalmanTracker(cfg)
    rng = np.random.default_rng(2)
    truth = np.array([80.0, -30.0])
    kf = KalmanFilter(dim_x=4, dim_z=2)
    kf.H = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0]])
    kf.R = np.eye(2) * cfg.lidar_sigma_m ** 2
    t_prev = None
    for k in range(40):
        t_ns = int(k * 1e8 + rng.integers(0, 2e7))  # uneven scan intervals
        truth = truth + np.array([1.5, 2.0]) * 0.1
        meas = truth + rng.normal(0.0, 0.5, 2)
        out = tr.update(t_ns, OWN, [det(*meas)])
        if t_prev is None:
            kf.x = np.array([*meas, 0.0, 0.0])
            kf.P = np.diag([kf.R[0, 0], kf.R[1, 1], cfg.init_speed_sigma_mps ** 2,
                            cfg.init_speed_sigma_mps ** 2])
        else:
            dt = (t_ns - t_prev) * 1e-9
            kf.F = np.array([[1, 0, dt, 0], [0, 1, 0, dt], [0, 0, 1, 0], [0, 0, 0, 1.0]])
            kf.Q = Q_continuous_white_noise(2, dt, cfg.accel_sigma_mps2 ** 2, block_size=2,
                                            order_by_dim=False)
            kf.predict()
            kf.update(meas)
        t_prev = t_ns
        # the tracker's plane is anchored at the own ship (origin here): compare directly
        assert np.allclose(tr.x[0], kf.x, atol=1e-6), (k, tr.x[0], kf.x)
        assert np.allclose(tr.P[0], kf.P, atol=1e-9), k
    (target,) = out
    assert target.speed_mps == pytest.approx(2.5, abs=0.3)
    assert target.vel_cov == pytest.approx((kf.P[2, 2], kf.P[2, 3], kf.P[3, 3]))


def test_the_imm_is_filterpys_imm_estimator():
    """With ``motion_model: imm``, one LiDAR track's mixed state, covariance and model
    probabilities scan by scan equal filterpy's IMMEstimator over three KalmanFilters (the
    constant-velocity model and coordinated turns either way at the configured rate) with
    the same transition probabilities, on a boat that runs straight, turns, and runs again."""
    from filterpy.common import Q_continuous_white_noise
    from filterpy.kalman import IMMEstimator, KalmanFilter

    from edge.imm import ct_transition

    cfg = TrackerConfig(gate_m=1e3, gate_chi2=1e9, max_age_s=2, confirm_hits=2, huber_k=1e6,
                        motion_model="imm", imm_turn_accel_sigma_mps2=0.3, imm_mode_time_s=10.0)
    tr = KalmanTracker(cfg)
    dt, w = 0.1, math.radians(cfg.imm_turn_rate_deg_s)
    models = []
    for rate, accel in ((0.0, cfg.accel_sigma_mps2), (w, cfg.imm_turn_accel_sigma_mps2),
                        (-w, cfg.imm_turn_accel_sigma_mps2)):
        kf = KalmanFilter(dim_x=4, dim_z=2)
        kf.H = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0]])
        kf.R = np.eye(2) * cfg.lidar_sigma_m ** 2
        kf.F = ct_transition(dt, rate) if rate else np.array(
            [[1, 0, dt, 0], [0, 1, 0, dt], [0, 0, 1, 0], [0, 0, 0, 1.0]])
        kf.Q = Q_continuous_white_noise(2, dt, accel ** 2, block_size=2, order_by_dim=False)
        models.append(kf)
    leave = 1.0 - math.exp(-dt / cfg.imm_mode_time_s)
    M = np.full((3, 3), leave / 2)
    np.fill_diagonal(M, 1.0 - leave)
    rng = np.random.default_rng(4)
    pos, course, speed = np.array([60.0, -20.0]), 0.3, 4.0
    imm = None
    for k in range(120):
        turn = math.radians(8.0) if 40 <= k < 80 else 0.0  # 8 deg/s to starboard for 4 s
        course += turn * dt
        pos = pos + speed * dt * np.array([math.cos(course), math.sin(course)])
        meas = pos + rng.normal(0.0, 0.3, 2)
        out = tr.update(k * 100_000_000, OWN, [det(*meas)])
        if imm is None:
            for kf in models:
                kf.x = np.array([*meas, 0.0, 0.0])
                kf.P = np.diag([kf.R[0, 0], kf.R[1, 1], cfg.init_speed_sigma_mps ** 2,
                                cfg.init_speed_sigma_mps ** 2])
            p = cfg.imm_turn_prior
            imm = IMMEstimator(models, np.array([1 - p, p / 2, p / 2]), M)
        else:
            imm.predict()
            imm.update(meas)
        assert np.allclose(tr.x[0], imm.x, atol=1e-6), (k, tr.x[0], imm.x)
        assert np.allclose(tr.P[0], imm.P, atol=1e-8), k
        assert np.allclose(tr.mu[0], imm.mu, atol=1e-9), (k, tr.mu[0], imm.mu)
        if k == 75:  # deep in the turn to starboard: that model leads
            assert int(np.argmax(tr.mu[0])) == 1, tr.mu[0]
    (target,) = out
    assert target.speed_mps == pytest.approx(speed, abs=0.3)
    assert math.degrees(target.course_rad) == pytest.approx(math.degrees(course) % 360, abs=5)


def test_the_imm_follows_a_turn_the_constant_velocity_filter_lags():
    """A boat turning 90 deg at 6 deg/s: during the turn the IMM's course stays within a few
    degrees of the truth, the constant-velocity filter's falls well behind."""
    rng = np.random.default_rng(5)
    errors: dict[str, list[float]] = {"cv": [], "imm": []}
    for model in errors:
        tr = KalmanTracker(TrackerConfig(gate_m=8, max_age_s=2, confirm_hits=2,
                                         motion_model=model))
        pos, course = np.array([80.0, 0.0]), 0.0
        for k in range(300):
            if 150 <= k < 300 and course < math.pi / 2:
                course = min(course + math.radians(6.0) * 0.1, math.pi / 2)
            pos = pos + 5.0 * 0.1 * np.array([math.cos(course), math.sin(course)])
            out = tr.update(k * 100_000_000, OWN, [det(*(pos + rng.normal(0, 0.5, 2)))])
            if 160 <= k < 300 and course < math.pi / 2 and out:
                err = (math.degrees(out[0].course_rad - course) + 180) % 360 - 180
                errors[model].append(abs(err))
    assert len(errors["imm"]) > 50
    assert np.percentile(errors["imm"], 95) < 8.0, np.percentile(errors["imm"], 95)
    print({m: round(float(np.percentile(e, 95)), 1) for m, e in errors.items()})
    assert np.percentile(errors["cv"], 95) > 2 * np.percentile(errors["imm"], 95)


def test_the_fast_target_is_the_constructors():
    """The tracker builds Targets without the frozen dataclass's __init__ (speed): the same
    object, field for field, and the defaults it does not set."""
    import dataclasses

    from edge.messages import Target

    tr = KalmanTracker(TrackerConfig(gate_m=8, max_age_s=2, confirm_hits=1))
    (fast,) = tr.update(0, OWN, [det(50, 10)])
    slow = Target(**{f.name: getattr(fast, f.name) for f in dataclasses.fields(Target)})
    assert fast == slow
    assert (fast.mmsi, fast.ship_name, fast.ais) == (0, "", "")
    assert dataclasses.replace(fast, status="L").status == "L"


def test_cpa_and_tcpa_of_a_crossing_target_and_its_risk_flag():
    """A boat 40 m north and 40 m east doing 5 m/s west, own ship still: it passes 40 m
    ahead, CPA 40 m; risk within 100 m / 300 s, none once past."""
    cfg = TrackerConfig(gate_m=8, max_age_s=2, confirm_hits=2, risk_cpa_m=100.0)
    tr = KalmanTracker(cfg)
    for k in range(30):
        out = tr.update(k * 100_000_000, OWN, [det(40.0, 40.0 - 0.5 * k)])
    (target,) = out
    assert target.cpa_m == pytest.approx(40.0, abs=1.5)
    assert target.tcpa_s == pytest.approx((40.0 - 0.5 * 29) / 5.0, abs=0.5)
    assert target.risk
    for k in range(30, 120):  # it crosses ahead at k = 80
        out = tr.update(k * 100_000_000, OWN, [det(40.0, 40.0 - 0.5 * k)])
    (target,) = out
    assert target.tcpa_s < 0
    assert not target.risk


def test_status_is_q_while_acquiring_then_t():
    tr = KalmanTracker(TrackerConfig(gate_m=8, max_age_s=2, confirm_hits=2))
    states = []
    for k in range(40):
        states += [t.status for t in tr.update(k * 100_000_000, OWN, [det(60.0 + 0.3 * k, 5.0)])]
    assert states[0] == "Q"
    assert states[-1] == "T"
    assert "Q" not in states[states.index("T"):]


def test_a_ship_sliding_out_of_view_keeps_its_speed():
    """A 40 m ship doing 3 m/s east, seen whole for 6 s, then behind an occluder that hides
    more of it each scan (its visible part's centre slows, then stops): the track refers the
    sighting to the end it still sees and keeps the ship's speed."""
    tr = KalmanTracker(TrackerConfig(gate_m=8, max_age_s=2, confirm_hits=2))
    edge_e = -4.0  # the occluder's edge: the hull east of it is hidden (the bow from k = 60)
    for k in range(120):
        t = k * 100_000_000
        centre = -40.0 + 0.3 * k
        bow, stern = centre + 20.0, centre - 20.0
        shown_bow = min(bow, edge_e)
        visible = shown_bow - stern
        d = det(80.0, (shown_bow + stern) / 2)
        d.length_m, d.orientation_rad = visible, math.pi / 2
        out = tr.update(t, OWN, [d])
        if k in (59, 110):
            (target,) = out
            assert target.speed_mps == pytest.approx(3.0, abs=0.3), (k, target.speed_mps)
            assert target.length_m > 35.0


def test_range_and_bearing_from_the_plane_are_the_geodetic_ones():
    """The tracker takes range and bearing from its tangent plane (cheap) turned by the
    meridians' convergence: within 1 mm and 1e-4 deg of edge.geo's anywhere within the
    plane's re-anchoring distance, at any latitude."""
    from edge.geo import range_bearing

    rng = np.random.default_rng(0)
    for lat0 in (10.0, 45.0, 63.44, -50.0):
        from edge.tangent_plane import TangentPlane

        tr = KalmanTracker(TrackerConfig())
        tr._anchor, tr._plane = (lat0, 10.0), TangentPlane(lat0, 10.0)
        for _ in range(50):
            o = rng.uniform(-1900, 1900, 2)
            la, lo, _ = ned_to_geodetic(np.array([[o[0], o[1], 0.0]]), lat0, 10.0, 0.0)
            own = NavState(0, float(la[0]), float(lo[0]), 0.0, 0.0)
            tla, tlo = tr._to_geodetic(o[None] + rng.uniform(-500, 500, (1, 2)))
            r0, b0 = range_bearing(own.lat_deg, own.lon_deg, tla[0], tlo[0])
            rel = tr._to_plane(tla, tlo) - tr._to_plane(np.array([own.lat_deg]),
                                                       np.array([own.lon_deg]))
            r1, b1 = tr._range_bearing(rel, own)
            assert abs(r1[0] - r0) < 1e-3
            assert abs((b1[0] - b0 + math.pi) % (2 * math.pi) - math.pi) < math.radians(1e-4)


def test_a_boat_turning_hard_keeps_its_track():
    """The constant-velocity model's process noise is small (straight runs are smooth), but
    not so small that a turn loses the boat: 90 deg at 6 deg/s at 5 m/s (0.5 m/s^2 across),
    one track throughout, within 2.5 m of the boat."""
    tr = KalmanTracker(TrackerConfig(gate_m=8, max_age_s=3, confirm_hits=3, confirm_frames=5))
    rng = np.random.default_rng(0)
    p, crs = np.array([80.0, -40.0]), math.radians(90.0)
    ids, errors = set(), []
    for k in range(300):
        if 100 <= k < 250 and crs < math.radians(180.0):  # 15 s of turn, 90 deg of it
            crs += math.radians(6.0) * 0.1
        p = p + 0.5 * np.array([math.cos(crs), math.sin(crs)])
        out = tr.update(k * 100_000_000, OWN, [det(*(p + rng.normal(0, 0.5, 2)))])
        for t in out:
            ids.add(t.track_id)
            n, e = t.range_m * math.cos(t.bearing_rad), t.range_m * math.sin(t.bearing_rad)
            errors.append(math.hypot(n - p[0], e - p[1]))
    assert len(ids) == 1
    assert max(errors) < 2.5, max(errors)


def test_a_config_with_the_old_coast_key_says_what_replaced_it():
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match="hold_hits"):
        TrackerConfig(report_coast_s=1.0)


@pytest.mark.parametrize("layout", ["scattered", "crossing lines"])
def test_candidate_pairs_are_every_pair_within_reach_sweep_or_tree(layout, monkeypatch):
    """The sweep and the k-d tree it falls back on (many pairs per point) both find every
    pair a dense distance matrix finds, once."""
    from edge import tracking

    rng = np.random.default_rng(3)
    if layout == "scattered":
        a, b = rng.uniform(-500, 500, (200, 2)), rng.uniform(-500, 500, (300, 2))
    else:  # along a north line and an east line: slices on either axis hold one line
        s = rng.uniform(-500, 500, (500, 1))
        pts = np.where(np.arange(500)[:, None] % 2, np.c_[s, 0 * s], np.c_[0 * s, s])
        a, b = pts[:200] + rng.normal(0, 1, (200, 2)), pts[200:]
    radius = rng.uniform(5, 30, len(a))
    dense = np.hypot(*(b[None] - a[:, None]).transpose(2, 0, 1)) <= radius[:, None]
    want = set(zip(*np.nonzero(dense), strict=True))
    for share in (tracking._SWEEP_MAX_SHARE, 0, 10**9):  # as set, tree only, sweep only
        monkeypatch.setattr(tracking, "_SWEEP_MAX_SHARE", share)
        i, j, d = tracking._pairs(a, b, radius)
        assert np.array_equal(d, b[j] - a[i])
        within = np.hypot(d[:, 0], d[:, 1]) <= radius[i]  # the callers' check
        assert set(zip(i[within].tolist(), j[within].tolist(), strict=True)) == want
        assert within.sum() == len(want)
        assert len(set(zip(i.tolist(), j.tolist(), strict=True))) == len(i)  # none twice


def test_the_planes_conversions_are_edge_geos_bit_for_bit():
    """TangentPlane's own arithmetic (fewer numpy calls) is edge.geo's, exactly."""
    from edge.geo import ecef_to_geodetic, geodetic_to_ecef
    from edge.tangent_plane import TangentPlane

    rng = np.random.default_rng(5)
    for lat0, lon0 in [(63.44, 10.40), (-33.9, 151.2), (0.0, -179.9), (89.9, 45.0)]:
        plane = TangentPlane(lat0, lon0)
        ne = rng.uniform(-3000, 3000, (300, 2))
        ecef = ne @ plane.rot + plane.ecef0
        la, lo, _ = ecef_to_geodetic(ecef[:, 0], ecef[:, 1], ecef[:, 2])
        got_la, got_lo = plane.to_geodetic(ne)
        assert np.array_equal(got_la, la)
        assert np.array_equal(got_lo, lo)
        back = (geodetic_to_ecef(la, lo, 0.0).reshape(-1, 3) - plane.ecef0) @ plane.rot.T
        assert np.array_equal(plane.to_plane(la, lo), back)
