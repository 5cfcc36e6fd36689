"""Sea clutter: the water filter measures the sea of each frame (its level, its spread and,
without an attitude source, its tilt), and a track must earn its place on the feed (M of N)."""

from __future__ import annotations

import math

import numpy as np

from edge.config import LidarPerceptionConfig, TrackerConfig, VesselConfig
from edge.geo import geodetic_to_ned, ned_to_geodetic, rotation_zyx
from edge.messages import NavState
from edge.perception.filters import fit_sea_surface, water_mask
from edge.perception.lidar_pipeline import sea_level
from edge.tracking import GeoDetection, KalmanTracker

OWN = NavState(t_ns=0, lat_deg=63.44, lon_deg=10.40, alt_m=0.0, heading_rad=0.0)


def rough_sea_frame(roll_deg: float, pitch_deg: float, heave_m: float, sigma_m: float,
                    seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Body-frame points of a tilted, heaving, rough sea (weak) and a low hull and a buoy
    (strong, standing just above the waves), as a LiDAR 2.5 m up sees them."""
    rng = np.random.default_rng(seed)
    n = 4000
    r = rng.uniform(5.0, 35.0, n)
    az = rng.uniform(-math.pi, math.pi, n)
    level = np.column_stack([r * np.cos(az), r * np.sin(az),
                             heave_m + rng.normal(0.0, sigma_m, n)])  # level frame, FRD
    crest = heave_m - 2.5 * sigma_m  # FRD: up is negative
    hull = np.column_stack([rng.uniform(18, 26, 300), rng.uniform(-6.5, -5.5, 300),
                            rng.uniform(crest - 1.0, crest, 300)])
    buoy = np.column_stack([rng.normal(12, 0.3, 80), rng.normal(8, 0.3, 80),
                            rng.uniform(crest - 2.0, crest, 80)])
    pts = np.vstack([level, hull, buoy])
    body = pts @ rotation_zyx(0.0, math.radians(pitch_deg), math.radians(roll_deg))
    inten = np.concatenate([rng.uniform(1, 8, n), rng.uniform(30, 90, 380)])
    kind = np.concatenate([np.zeros(n, int), np.ones(300, int), np.full(80, 2)])
    return body.astype(np.float32), inten.astype(np.float32), kind


def test_the_sea_plane_is_fitted_without_an_attitude_source():
    xyz, inten, _ = rough_sea_frame(roll_deg=8.0, pitch_deg=-3.0, heave_m=0.4, sigma_m=0.25)
    sea = fit_sea_surface(xyz, inten, 0.0, 10.0)
    assert sea is not None
    assert sea.fitted_tilt
    assert abs(math.degrees(sea.roll_rad) - 8.0) < 0.3
    assert abs(math.degrees(sea.pitch_rad) + 3.0) < 0.3
    assert abs(sea.level_z - 0.4) < 0.05
    assert abs(sea.sigma_m - 0.25) < 0.05


def test_with_a_known_attitude_only_the_level_and_spread_are_measured():
    xyz, inten, _ = rough_sea_frame(roll_deg=8.0, pitch_deg=-3.0, heave_m=-0.6, sigma_m=0.5)
    sea = fit_sea_surface(xyz, inten, 0.0, 10.0, math.radians(8.0), math.radians(-3.0))
    assert sea is not None
    assert not sea.fitted_tilt
    assert abs(sea.level_z + 0.6) < 0.06
    assert abs(sea.sigma_m - 0.5) < 0.08


def test_the_water_filter_takes_the_sea_and_keeps_low_hulls_and_buoys():
    cfg = LidarPerceptionConfig()
    vessel = VesselConfig()
    xyz, inten, kind = rough_sea_frame(roll_deg=10.0, pitch_deg=3.0, heave_m=0.5, sigma_m=0.5)
    sea = sea_level(xyz, inten, cfg, vessel, None)  # no attitude at all
    water = water_mask(xyz, inten, sea.level_z, sea.band_m, cfg.water_intensity_max,
                       sea.below_m, sea.roll_rad, sea.pitch_rad, sea.crest_m)
    assert water[kind == 0].mean() > 0.99
    assert not water[kind > 0].any()
    # what the filter did before it measured the sea: a level plane at the waterline
    z = xyz[:, 2]
    old = ((np.abs(z) <= cfg.water_band_m) & (inten < cfg.water_intensity_max)) | \
        (z > cfg.below_water_m)
    assert old[kind == 0].mean() < 0.7


def _det(n: float, e: float) -> GeoDetection:
    lat, lon, _ = ned_to_geodetic(np.array([[n, e, 0.0]]), OWN.lat_deg, OWN.lon_deg, 0.0)
    return GeoDetection(float(lat[0]), float(lon[0]), 20)


def test_clutter_that_does_not_persist_never_reaches_the_feed():
    """Sea clutter pops up for a frame or two at random places; a buoy is there every frame.
    M = 3 of N = 5: only the buoy is ever reported, within its first three frames."""
    rng = np.random.default_rng(3)
    tr = KalmanTracker(TrackerConfig(gate_m=8.0, max_age_s=3.0, confirm_hits=3,
                                      confirm_frames=5))
    reported: dict[int, int] = {}
    first_buoy = None
    for k in range(600):
        dets = [_det(30.0, 10.0)]
        if k % 3 == 0:  # a clutter blob, seen in two consecutive frames at most
            a = rng.uniform(0, 2 * math.pi)
            r = rng.uniform(12, 20)
            dets.append(_det(r * math.cos(a), r * math.sin(a)))
        for t in tr.update(k * 100_000_000, OWN, dets):
            reported[t.track_id] = reported.get(t.track_id, 0) + 1
            if first_buoy is None and abs(t.range_m - math.hypot(30, 10)) < 1:
                first_buoy = k
    assert len(reported) == 1
    assert first_buoy is not None
    assert first_buoy <= 2


def test_a_coasting_track_is_not_reported_for_long():
    """ARPA's continuity rule: reported while seen on 5 of its last 10 scans, then coasting
    unreported (kept for re-association), then lost once when unseen for max_age_s."""
    tr = KalmanTracker(TrackerConfig(gate_m=8.0, max_age_s=3.0, confirm_hits=2))
    for k in range(5):
        tr.update(k * 100_000_000, OWN, [_det(40.0, 0.0)])
    # last seen at 0.4 s (scan 4): scans 5-9 still hold 5 of the last 10, scan 10 not
    status = ["".join(t.status for t in tr.update(k * 100_000_000, OWN, []))
              for k in range(5, 40)]
    assert all(s in ("Q", "T") for s in status[:5]), status
    assert status[5:30] == [""] * 25
    assert status[30:] == ["L", "", "", "", ""]


def test_a_quay_seen_in_part_does_not_sail_away():
    """A quay face seen in part: its visible centre slides along the face as the own ship
    passes (1.5 m a frame here). Its track stays on the quay, at zero speed, when it coasts."""
    tr = KalmanTracker(TrackerConfig(gate_m=8.0, max_age_s=3.0, confirm_hits=3,
                                      confirm_frames=5))
    for k in range(8):
        d = _det(60.0, -20.0 + 1.5 * k)
        d.class_name, d.class_prob, d.length_m = "quay", 0.9, 30.0
        out = tr.update(k * 100_000_000, OWN, [d])
    assert out
    assert out[0].speed_mps == 0.0
    for k in range(8, 13):  # no longer seen: coasts in place (reported while 5 of 10 hold)
        out = tr.update(k * 100_000_000, OWN, [])
    assert [t.status for t in out] == ["T"]  # a static class: its (zero) velocity is known
    assert out[0].speed_mps == 0.0
    east = np.asarray(geodetic_to_ned(np.array([out[0].lat_deg]), np.array([out[0].lon_deg]),
                                      np.zeros(1), OWN.lat_deg, OWN.lon_deg, 0.0)).reshape(3)[1]
    assert -21.0 < east < -8.0  # on the face it was seen on, not carried 15 m along it
